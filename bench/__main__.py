"""`python -m safecontract.bench [NAME ...]` (or `./dev bench NAME`): run benchmarks, print tables of medians.

Names: guard (the guard core), proxy (relay overhead), dashboard (Rerun sink on/off),
pusht_expert, aloha_expert, all (guard + proxy + dashboard).
"""

from __future__ import annotations

import importlib
import sys

SUITES = ("guard", "proxy", "dashboard", "pusht_expert", "aloha_expert")


def main(argv: list[str]) -> int:
    names = argv or ["guard"]
    if names == ["all"]:
        names = ["guard", "proxy", "dashboard"]
    for name in names:
        if name in ("-h", "--help"):
            print(__doc__)
            return 0
        if name not in SUITES:
            print(f"unknown benchmark {name!r}; choose from {', '.join(SUITES)} or all", file=sys.stderr)
            return 2
    for name in names:
        module = importlib.import_module(f"safecontract.bench.{name}")
        rc = module.main([]) if len(names) > 1 else module.main(argv[1:] if argv else [])
        if rc:
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
