"""DESIGN.md's module map names every module: a module added without its line fails here."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _modules() -> list[str]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "*.py"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    return [m for m in out if not m.startswith(("tests/", "docs/")) and (ROOT / m).exists()]


def test_every_module_and_folder_is_in_the_design_map() -> None:
    text = (ROOT / "DESIGN.md").read_text()
    words = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*(?:\.py)?", text))
    missing = []
    for module in _modules():
        path = Path(module)
        for folder in path.parents[:-1]:
            if f"{folder.name}/" not in text:
                missing.append(f"{folder}/")
        name = path.name
        if name == "__init__.py":
            continue
        # A folder's line may list its modules by stem (commands/, bench/): either spelling counts.
        if name not in words and path.stem not in words:
            missing.append(module)
    assert not missing, f"DESIGN.md's map does not name: {sorted(set(missing))}"


def test_the_map_names_no_module_that_does_not_exist() -> None:
    text = (ROOT / "DESIGN.md").read_text()
    layout = text[text.index("## Layout"):text.index("## Dependency direction")]
    names = {Path(m).name for m in _modules()} | {p.name for p in (ROOT / "tests").glob("*.py")}
    names.add("deploy.py")  # OpenVLA's server script, named for its protocol
    listed = set(re.findall(r"(?<![\w*])([a-z][a-z0-9_]*\.py)\b", layout))
    assert listed <= names, f"DESIGN.md's map names modules that do not exist: {sorted(listed - names)}"
