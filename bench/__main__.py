"""`python -m safecontract.bench NAME [ARGS...]` (or `./dev bench NAME [ARGS...]`): run a benchmark.

NAME: guard (the guard core), proxy (relay overhead), dashboard (Rerun sink on/off),
pusht_expert, pusht_shifts (the expert in shifted worlds), aloha_expert, failure_probe (the fitted
monitor families on the shipped Diffusion, in and out of distribution), samples (sample dispersion's cost
at --samples 1 / 4 / 8 against the shipped VQ-BeT), or all (guard + proxy +
dashboard with their defaults).
ARGS go to the benchmark (try `NAME --help`). Every benchmark prints a table of medians.
"""

from __future__ import annotations

import importlib
import sys

SUITES = ("guard", "proxy", "dashboard", "pusht_expert", "pusht_shifts", "aloha_expert", "failure_probe", "samples")


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    name, rest = argv[0].replace("-", "_"), argv[1:]
    if name == "all":
        for suite in ("guard", "proxy", "dashboard"):
            rc = importlib.import_module(f"safecontract.bench.{suite}").main(rest)
            if rc:
                return rc
        return 0
    if name not in SUITES:
        print(f"unknown benchmark {argv[0]!r}; choose from {', '.join(SUITES)} or all", file=sys.stderr)
        return 2
    return int(importlib.import_module(f"safecontract.bench.{name}").main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
