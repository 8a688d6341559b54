"""Packaging: pyproject's package list matches the tree, and a built wheel carries the paper's data.

The repository root is the ``safecontract`` package (``package-dir = {"safecontract" = "."}``) and the
package list is explicit, so a new folder with an ``__init__.py`` that is not listed would silently be
left out of every wheel (the import works from the checkout, fails after ``pip install``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Folders of the checkout that are not part of the installed package.
NOT_PACKAGED = {"tests", "docs", "docker", "build", "dist", "runs"}


def _config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _listed_packages() -> set[str]:
    return set(_config()["tool"]["setuptools"]["packages"])


def _package_folders() -> set[str]:
    """Dotted names of every folder of the tree that holds an __init__.py (the root is `safecontract`)."""
    found = set()
    for folder, subdirs, files in os.walk(ROOT):
        rel = Path(folder).relative_to(ROOT)
        # Prune hidden folders (.venv, .git), caches and the folders that are not shipped.
        subdirs[:] = [d for d in subdirs if not d.startswith(".") and d != "__pycache__"
                      and not (rel == Path(".") and d in NOT_PACKAGED)]
        if "__init__.py" in files:
            found.add(".".join(("safecontract", *rel.parts)))
    return found


def test_every_package_folder_is_listed_in_pyproject() -> None:
    missing = _package_folders() - _listed_packages()
    assert not missing, f"add these to [tool.setuptools] packages in pyproject.toml: {sorted(missing)}"


def test_every_listed_package_exists() -> None:
    for name in _listed_packages():
        folder = ROOT.joinpath(*name.split(".")[1:])
        assert folder.is_dir(), f"pyproject lists {name} but {folder} does not exist"


def test_the_paper_data_is_declared_as_package_data() -> None:
    cfg = _config()["tool"]["setuptools"]
    assert "safecontract.data.paper_table1" in cfg["packages"]
    globs = cfg["package-data"]["safecontract.data.paper_table1"]
    data = sorted(p.name for p in (ROOT / "data" / "paper_table1").iterdir() if p.is_file())
    assert data, "data/paper_table1 is empty"
    covered = {name for name in data if any(Path(name).match(g) for g in globs)}
    assert covered == set(data), f"package-data misses {sorted(set(data) - covered)}"


def test_license_is_an_spdx_string() -> None:
    # A TOML table is deprecated (setuptools prints a warning block on every build).
    assert isinstance(_config()["project"]["license"], str)


def test_built_wheel_contains_every_package_and_the_paper_data(tmp_path: Path) -> None:
    # Build from a copy: setuptools writes build/ and *.egg-info next to the sources.
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".*", "__pycache__", "*.egg-info", "build", "dist",
                                                             "runs", "test-artifacts", "*.rrd"))
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--disable-pip-version-check",
         "-q", str(src), "-w", str(tmp_path)],
        capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # The quiet set-up: no setuptools warning blocks (license table, undeclared data package, ...).
    assert "Warning" not in proc.stderr and "!!" not in proc.stderr, proc.stderr
    (wheel,) = tmp_path.glob("safecontract-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in _package_folders():
        init = "/".join(pkg.split(".")) + "/__init__.py"
        assert init in names, f"{init} missing from the wheel"
    for data in (ROOT / "data" / "paper_table1").iterdir():
        assert f"safecontract/data/paper_table1/{data.name}" in names
    assert not any(n.startswith("safecontract/tests/") for n in names)
