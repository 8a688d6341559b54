"""`safecontract demo`'s parts that need no services: sources, the finding, the length check, the heat map."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from safecontract.lab.demo_sources import (
    GIVEN,
    LEARNED,
    SYNTHETIC,
    TASK_PROFILES,
    checkpoint_root,
    resolve_sources,
)
from safecontract.lab.demo_summary import finding_lines, format_demo_summary, signature, trust_lines


def _checkpoint(folder: Path, *, complete: bool = True) -> Path:
    folder.mkdir(parents=True)
    (folder / "config.json").write_text("{}")
    if complete:
        (folder / "model.safetensors").write_bytes(b"")
    return folder


def test_synthetic_profiles_by_default_and_they_say_so(tmp_path: Path) -> None:
    src = resolve_sources("pusht", root=tmp_path)
    assert src.kind == SYNTHETIC and src.specs == tuple(TASK_PROFILES["pusht"])
    assert "SYNTHETIC" in src.headline() and "not learned policies" in src.headline()
    assert all(d.startswith("synthetic: ") for d in src.descriptions.values())


def test_learned_checkpoints_are_used_when_at_least_two_are_found(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    _checkpoint(tmp_path / "pusht" / "act_b")
    assert resolve_sources("pusht", root=tmp_path).kind == SYNTHETIC  # one is not a comparison
    _checkpoint(tmp_path / "pusht" / "act_a")
    _checkpoint(tmp_path / "pusht" / "half_written", complete=False)
    monkeypatch.setenv("SAFECONTRACT_CHECKPOINTS", str(tmp_path))
    assert checkpoint_root() == tmp_path
    src = resolve_sources("pusht")
    assert src.kind == LEARNED
    assert [Path(s).name for s in src.specs] == ["act_a", "act_b"]
    assert "learned policies" in src.headline()
    assert resolve_sources("aloha-transfer-cube").kind == SYNTHETIC  # checkpoints are per task


def test_given_sources_win(tmp_path: Path) -> None:
    _checkpoint(tmp_path / "pusht" / "a")
    _checkpoint(tmp_path / "pusht" / "b")
    src = resolve_sources("pusht", ["pusht-expert+stall", "ws://127.0.0.1:1"], root=tmp_path)
    assert src.kind == GIVEN and src.specs == ("pusht-expert+stall", "ws://127.0.0.1:1")
    assert src.descriptions == {"pusht-expert+stall": "synthetic fault profile",
                                "ws://127.0.0.1:1": "your policy server"}


@pytest.mark.parametrize("spec", [s for profiles in TASK_PROFILES.values() for s in profiles])
def test_every_default_profile_is_a_valid_fault_spec(spec: str) -> None:
    from safecontract.sim_server.policies import split_policy_spec
    from safecontract.sim_server.policies.faults import parse_fault_specs

    base, faults = split_policy_spec(spec)
    assert base in ("pusht-expert", "aloha-expert")
    parse_fault_specs(faults)  # raises on an unknown fault or parameter


def _m(auroc: float, lo: float, hi: float) -> dict[str, Any]:
    return {"auroc": auroc, "ci95": [lo, hi], "p_value": 0.01, "p_holm": 0.05, "n": 20}


def _selection(monitors: dict[str, float], length: float, supported: int | None = None) -> dict[str, Any]:
    """A ranking whose first ``supported`` monitors (default: those with AUROC >= 0.6) are recommended."""
    ranking = sorted(monitors, key=lambda k: -monitors[k])
    n = sum(1 for k in ranking if monitors[k] >= 0.6) if supported is None else supported
    sel = {"n_success": 10, "n_failure": 10, "ranking": ranking,
           "monitors": {k: _m(v, v - 0.1, min(1.0, v + 0.1)) for k, v in monitors.items()},
           "baselines": {"episode_length": _m(length, length - 0.05, 1.0)},
           "recommended": {"primary": ranking[:1][:n], "secondary": ranking[1:n], "avoid": ranking[n:]},
           "warnings": []}
    if length >= monitors[ranking[0]] - 0.05:
        sel["warnings"].append("LENGTH CONFOUND: episode length alone predicts failure ...")
    return sel


def test_signature_is_length_normalised_under_the_length_confound() -> None:
    confounded = _selection({"total_variation": 0.95, "jerk_violations": 0.93, "jerk_rms": 0.81}, length=1.0)
    name, entry, normalised = signature(confounded)
    assert (name, entry["auroc"], normalised) == ("jerk_rms", 0.81, True)
    clean = _selection({"total_variation": 0.95, "stall_rate": 0.7}, length=0.6)
    assert signature(clean)[:1] == ("total_variation",) and signature(clean)[2] is False
    assert signature({"ranking": []}) is None
    # Only a recommended monitor is a signature: when the ranking marks every monitor "avoid" there is none,
    # and under the confound a length-driven one alone is none either.
    assert signature(_selection({"stall_rate": 0.55, "jerk_rms": 0.52}, length=0.5, supported=0)) is None
    only_sums = _selection({"total_variation": 0.95, "jerk_rms": 0.81}, length=1.0, supported=1)
    assert signature(only_sums) is None


def _results(sel_a: dict[str, Any], sel_b: dict[str, Any] | None) -> dict[str, Any]:
    trust = {"executed_steps": 1000, "steps_modified": 5, "steps_modified_fraction": 0.005,
             "false_alarms_on_successes": {"k": 1, "n": 10, "rate": 0.1, "wilson_ci95": [0.02, 0.4]},
             "detection_on_failures": {"k": 9, "n": 10, "rate": 0.9, "wilson_ci95": [0.6, 0.98]},
             "lead_time_steps": {"median": 120.0}}
    b: dict[str, Any] = {"summary": {"episodes": 20, "successes": 10, "violations": {}}, "trust": trust}
    if sel_b is None:
        b["selection_error"] = 'HTTP 422: {"detail": "need at least 5 successful and 5 failed episodes"}'
    else:
        b["selection"] = sel_b
        b["prefix_selection"] = sel_b
    return {"sources": {"kind": "synthetic"}, "prefix_steps": 50,
            "alarm": {"kind": "episode_cusum", "n_episodes": 50, "beta": 0.05},
            "profiles": {"A": {"summary": {"episodes": 20, "successes": 10, "violations": {"velocity": 3}},
                               "trust": trust, "selection": sel_a, "prefix_selection": sel_a}, "B": b}}


def test_the_finding_says_whether_the_signatures_differ() -> None:
    noise = _selection({"jerk_violations": 0.99, "jerk_violation_rate": 0.97, "stall_rate": 0.5}, length=1.0)
    stall = _selection({"stall_rate": 0.82, "jerk_rms": 0.4}, length=1.0)
    text = "\n".join(finding_lines(_results(noise, stall)))
    assert "jerk_violation_rate" in text and "stall_rate" in text
    assert "different failure sources light up different monitors" in text
    same = "\n".join(finding_lines(_results(stall, stall)))
    assert "same monitor (stall_rate): no difference shown" in same
    one = "\n".join(finding_lines(_results(stall, None)))
    assert "only one source has a supported signature" in one
    # a source whose ranking supports no monitor is said to have none, never given the best "avoid" one
    chance = _selection({"stall_rate": 0.58, "jerk_rms": 0.52}, length=0.5, supported=0)
    text = "\n".join(finding_lines(_results(noise, chance)))
    assert "no monitor is told apart from chance" in text and "only one source has a supported signature" in text
    none = "\n".join(finding_lines(_results(chance, chance)))
    assert "=> no source has a signature the statistics support" in none and "stall_rate" not in none


def test_the_summary_prints_readings_the_length_check_and_trust_numbers() -> None:
    from safecontract.proxy.selection.ranking import format_ranking_table

    noise = _selection({"jerk_violations": 0.99, "jerk_violation_rate": 0.97}, length=1.0)
    text = format_demo_summary(_results(noise, None), format_ranking_table)
    assert "signature: jerk_violation_rate  AUROC 0.97 [0.87, 1.00]  ->  jerky:" in text
    assert "length check: CONFOUNDED: episode length alone AUROC 1.00" in text
    assert "the signature is the best length-normalised monitor instead of jerk_violations" in text
    assert "first 50 steps only (length-free" in text
    assert "not available: need at least 5 successful and 5 failed episodes" in text  # source B
    trust = "\n".join(trust_lines(_results(noise, None)))
    assert "5/1,000 (0.50%)" in trust and "1/10 [0.02, 0.40]" in trust and "9/10 [0.60, 0.98]" in trust
    assert "from 50 held-out demonstration episodes" in trust
    with_nominal = _results(noise, None)
    with_nominal["nominal"] = {"spec": "pusht-expert", "summary": {"episodes": 10, "successes": 10, "violations": {}},
                               "trust": {"executed_steps": 1200, "steps_modified": 0, "steps_modified_fraction": 0.0,
                                         "false_alarms_on_successes": {"k": 0, "n": 10, "wilson_ci95": [0.0, 0.28]},
                                         "detection_on_failures": {"k": 0, "n": 0}, "lead_time_steps": {}}}
    text = format_demo_summary(with_nominal, format_ranking_table)
    assert "pusht-expert (nominal)" in text and "0/1,200 (0.00%)" in text and "0/10 [0.00, 0.28]" in text


def test_heat_map_has_a_row_per_source(tmp_path: Path) -> None:
    from safecontract.lab.heatmap import write_auroc_heatmap

    noise = _selection({"jerk_violations": 0.99, "stall_rate": 0.5}, length=1.0)
    path = write_auroc_heatmap([("noise", noise), ("stall", {"error": "need at least 5 ..."})], tmp_path / "h.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_cli_defaults() -> None:
    from safecontract.cli import build_parser
    from safecontract.lab.demo import DEFAULT_EPISODES

    args = build_parser().parse_args(["demo"])
    # --episodes resolves per flow: 20 per source with --synthetic, DEFAULT_TEST_EPISODES per world otherwise
    assert args.episodes is None and DEFAULT_EPISODES == 20 and args.profiles is None and args.camera is True
    assert args.synthetic is False and args.checkpoint is None
    assert build_parser().parse_args(["demo", "--no-camera"]).camera is False
