"""Re-score an experiment folder's detection study at other false-alarm budgets, without running an episode.

    python -m safecontract.lab.experiment.rescore DIR --beta 0.1 --beta 0.2 [--out FILE.json]

The thresholds of ``--detection`` are conformal quantiles at the folder's β; a stricter or looser β moves every
threshold (and so TPR, FPR and lead) while the rollouts stay what they were. This recomputes
``policies[NAME].detection`` (``detection.detection_results``) from the folder's run folders at each β given and
writes ``{beta: {policy: detection}}`` (default ``DIR/detection-rescored.json``), with one line per policy, world and
β on stdout (the dynamics residual and the world's best entry). ``results.json`` is left as it is: the folder's
identity is its own β.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any


def rescore(out: Path, betas: list[float]) -> dict[str, dict[str, Any]]:
    """{str(beta): {policy spec: detection dict}} for the detection study in the experiment folder OUT."""
    from safecontract.lab.demos import load_demos
    from safecontract.lab.experiment.analysis import monitor_config_for, round_tree
    from safecontract.lab.experiment.config import CONFIG_FILE, IDENTITY_KEYS, ExperimentConfig
    from safecontract.lab.experiment.detection import detection_results

    meta = json.loads((out / CONFIG_FILE).read_text())
    ident = meta["config"]
    if not ident.get("detection"):
        raise ValueError(f"{out} holds no detection study (its experiment ran without --detection)")
    cfg = ExperimentConfig(out=str(out), nominal=False, **{k: ident[k] for k in IDENTITY_KEYS if k in ident})
    contract = json.loads((out / "contract.json").read_text())
    config = monitor_config_for(contract, load_demos(out / "demos" / "demos.npz"))
    results_path = out / "results.json"
    shifts = json.loads(results_path.read_text()).get("shifts") or {} if results_path.exists() else {}
    expert = {w: (row.get("expert") or {}).get("success_rate") for w, row in shifts.items()}
    # Rounded as results.json is (analysis.round_tree): the same study compares equal.
    return round_tree({str(b): {spec: detection_results(out, replace(cfg, beta=float(b)), spec, meta["folders"][spec],
                                                        contract, config, expert) for spec in cfg.policies}
                       for b in betas})


def summary_lines(scored: dict[str, dict[str, Any]], monitor: str = "dynamics_residual") -> list[str]:
    """One line per (beta, policy, world): MONITOR's balanced accuracy, TPR, FPR and lead, and the best entry."""
    def f(x: Any) -> str:
        return "-" if x is None else f"{x:.2f}"

    lines = []
    for beta, policies in scored.items():
        for spec, det in policies.items():
            if "error" in det:
                lines.append(f"beta {beta}  {spec}: {det['error']}")
                continue
            for world, wd in det["shifts"].items():
                m = wd["monitors"].get(monitor) or {}
                best = wd.get("best")
                b = wd["monitors"].get(best) or {}
                lines.append(f"beta {beta}  {Path(spec).name:<28} {world:<18} {monitor} bal.acc "
                             f"{f(m.get('balanced_accuracy'))} TPR {f(m.get('tpr_shift'))} FPR id {f(m.get('fpr_id'))} "
                             f"lead {m.get('lead_steps_median')} | best {best} {f(b.get('balanced_accuracy'))}")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m safecontract.lab.experiment.rescore",
                                description=__doc__.split("\n\n")[2].strip())
    p.add_argument("folder", type=Path, help="an experiment folder (safecontract experiment --detection --out DIR)")
    p.add_argument("--beta", type=float, action="append", required=True,
                   help="a false-alarm budget in (0, 1), repeatable")
    p.add_argument("--out", type=Path, default=None,
                   help="where to write the JSON (default DIR/detection-rescored.json)")
    args = p.parse_args(argv)
    if not all(0 < b < 1 for b in args.beta):
        print("error: every --beta must be in (0, 1)", file=sys.stderr)
        return 2
    try:
        scored = rescore(args.folder, args.beta)
    except (OSError, ValueError, KeyError) as exc:
        print(f"error: {args.folder}: {exc}", file=sys.stderr)
        return 2
    path = args.out or args.folder / "detection-rescored.json"
    path.write_text(json.dumps(scored, indent=1))
    print("\n".join(summary_lines(scored)))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
