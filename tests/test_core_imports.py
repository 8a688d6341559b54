"""The guard core must import with numpy and scipy alone: no service, torch, rerun or simulators."""

from __future__ import annotations

import json
import subprocess
import sys

FORBIDDEN = ("torch", "rerun", "fastapi", "uvicorn", "starlette", "websockets", "msgpack", "gymnasium",
             "mujoco", "pymunk", "lerobot", "prometheus_client", "sqlite3", "asyncio")


def _modules_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys, json; print(json.dumps(sorted(sys.modules)))"],
        check=True, capture_output=True, text=True,
    ).stdout
    return set(json.loads(out.strip().splitlines()[-1]))


def test_public_api_imports_with_numpy_and_scipy_only() -> None:
    mods = _modules_after(
        "from safecontract.proxy import Contract, SafetyGuard, calibrate, select_monitors, "
        "Enforcer, MonitorConfig, StreamingMonitors, BernoulliCUSUM, ConformalScorer"
    )
    leaked = sorted(m for m in mods if m.split(".")[0] in FORBIDDEN)
    assert not leaked, f"guard core imported {leaked}"
    assert "numpy" in mods and "scipy" in mods
    assert not any(m.startswith("safecontract.proxy.service") for m in mods)
    assert not any(m.startswith(("safecontract.clients", "safecontract.sim_server", "safecontract.lab",
                                 "safecontract.wire", "safecontract.dashboard"))
                   for m in mods)


def test_the_compiled_kernels_are_imported_only_when_a_guard_may_use_them() -> None:
    # numba (and its compiler) load with a guard that may use them, never with the package or the CLI.
    mods = _modules_after("import safecontract.proxy, safecontract.proxy.guard, safecontract.proxy.jit")
    assert not any(m.split(".")[0] in ("numba", "llvmlite") for m in mods)
    mods = _modules_after("import numpy as np\nfrom safecontract.proxy import Contract, SafetyGuard\n"
                          "g = SafetyGuard(Contract.box(-np.ones(2), np.ones(2), 0.5), backend='numpy')\n"
                          "g.step(np.zeros((3, 2)))")
    assert not any(m.split(".")[0] in ("numba", "llvmlite") for m in mods)
    assert not any(m.startswith("safecontract.proxy") and "numba" in m for m in mods)


def test_package_import_is_light() -> None:
    mods = _modules_after("import safecontract")
    assert "numpy" not in mods


def test_no_bare_proxy_module_is_installed(tmp_path) -> None:
    # The PyPI package `proxy.py` owns the top-level name `proxy`; we must never shadow it.
    # Run outside the repo: the repo root itself has a proxy/ folder (it is safecontract/proxy).
    r = subprocess.run([sys.executable, "-c", "import proxy"], capture_output=True, text=True, cwd=tmp_path,
                       check=False)
    assert r.returncode != 0 and "No module named 'proxy'" in r.stderr
