"""Test markers: ``slow`` and ``integration``, applied here by file and by test name.

    pytest -m "not slow"            the fast subset: core and unit tests, the recipes, the policy server
    pytest -m "not integration"     only tests that stay inside one process and start no server
    pytest                          everything (what ./dev test and .ci/run run)

The markers are applied in ``pytest_collection_modifyitems`` from the tables below, so test files
need no decorators and can be moved or split freely (matching is by file name and test function
name, every parameter set, or one ``name[id]``). A test renamed or moved out of its file leaves an
entry that matches nothing: a run that collects that file whole names such entries at its end.
Under ``-m "not slow"`` the ``SLOW_FILES`` are not even imported (torch, MuJoCo, the lab).

- ``slow``: the test (or its file's fixtures) runs a simulator episode, loads torch/LeRobot, starts a
  browser, Docker tooling, a process stack, a real proxy server per test or an experiment, or took
  more than about 2 s on the project's 2-core machine (``--durations``).
- ``integration``: the test crosses a process or network boundary (a real server on loopback, a
  child process, a simulator driven end to end), whether fast or slow. Files that import the loopback
  policy server of ``upstream_fixtures.py`` are marked automatically.

The rule for a new test file: it is unmarked, so it counts as fast and runs in ``-m "not slow"``.
That is only right if it *is* fast: if it needs a simulator, torch, a browser, Docker tooling or
subprocess stacks, or any of its tests takes more than ~2 s, add it to ``SLOW_FILES`` (or the test
to ``SLOW_TESTS``) in the same change. To keep that honest, a run that includes unmarked tests lists
those that took longer than ``FAST_BUDGET_S`` in its terminal summary.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from pathlib import Path

import pytest
from _pytest.mark.expression import Expression

# Whole files that are slow (simulators, torch, browsers, Docker tooling, stacks, experiments).
SLOW_FILES: frozenset[str] = frozenset(
    {
        "test_aloha.py",
        "test_aloha_proxy.py",
        "test_cli_signals.py",
        "test_dashboard_browser.py",
        "test_demo_run.py",
        "test_docker.py",
        "test_experiment.py",
        "test_lerobot_dataset.py",
        "test_lerobot_policy.py",
        "test_lerobot_through_proxy.py",
        "test_pusht.py",
        "test_runner.py",
        "test_shifts.py",  # gym-pusht episodes in shifted worlds, a sim run through the CLI (~15 s)
        "test_train.py",  # trains tiny LeRobot policies, a subprocess, PushT episodes (~45 s)
        "test_service_persistence.py",
        # Real servers in child processes, retry loops and deadlines measured in seconds:
        "test_service_openpi_exact.py",
        "test_service_openvla.py",
        "test_reliability_holds.py",
        "test_reliability_isolation.py",
        "test_reliability_durability.py",
        "test_reliability_openapi.py",
        "test_service_first_chunk.py",  # ~1 s a test: each waits out upstream timeouts and a 1011 close
        # A real proxy (uvicorn) and upstream per test: 0.1-0.3 s each of start, waits and stop, 116
        # tests, a third of the fast subset's time (12 s + 6 s at load average 2).
        "test_service_relay.py",
        "test_service_rest.py",
        # The first test in a fresh clone compiles the numba kernels (15-25 s; cached afterwards).
        "test_kernels.py",
    }
)

# Single slow tests in otherwise fast files: (file name, test function name), every parameter of it,
# or (file name, "name[id]"), one parameter set (the ids `pytest --collect-only -q` prints).
SLOW_TESTS: frozenset[tuple[str, str]] = frozenset(
    {
        # 3-5 s: calibrates and replays 200 fresh nominal episodes
        ("test_alarm.py", "test_episode_calibrated_false_alarm_rate_is_at_most_beta_on_fresh_nominal_episodes"),
        # 2-3 s: pip builds a wheel
        ("test_packaging.py", "test_built_wheel_contains_every_package_and_the_paper_data"),
        ("test_dashboard.py", "test_robot_observation_frames_state_and_the_session_panel"),  # 3-8 s: sink + ranking
        ("test_demo.py", "test_heat_map_has_a_row_per_source"),  # ~2 s: imports matplotlib
        ("test_dashboard.py", "test_unreachable_viewer_never_blocks"),  # 12 s: waits out connect timeouts
        ("test_dashboard.py", "test_slow_viewer_never_slows_publishing"),  # 1-3 s per isolation mode
        ("test_experiment_detection.py", "test_experiment_detection_end_to_end"),  # a real stack, ~60 s
        ("test_experiment_detection.py", "test_detection_scores_a_world_that_answers_differently"),  # ~2-4 s
        ("test_policy_alarm.py", "test_rest_calibrates_a_stored_contract_on_the_policys_rollouts"),  # a server
        ("test_policy_alarm.py", "test_a_proxy_session_raises_the_policy_alarm_from_the_robots_observations"),
        ("test_policy_alarm.py", "test_the_proxy_calibrates_the_policy_alarm_on_the_sessions_it_recorded"),  # ~8 s
        ("test_policy_alarm.py", "test_a_proxy_that_does_not_record_rollouts_says_how_to"),  # the server fixture
        ("test_stats.py", "test_bootstrap_ci_seeded_and_consistent_with_a_loop"),  # 2.4 s: a Python-loop reference
        # Seconds below: -m "not slow" runs at load average 6-8 (about 2.5x a quiet machine's times).
        # The users of the recording fixture: it records a run through the sink, in a child process (9 s)
        # and in a thread (4 s).
        ("test_dashboard.py", "test_recording_has_the_session_trees"),
        ("test_dashboard.py", "test_logged_actions_match_published_and_stay_in_bounds"),
        ("test_dashboard.py", "test_violations_markers_and_log_entries_match"),
        ("test_dashboard.py", "test_detector_monitors_outcome_and_faults"),
        ("test_dashboard.py", "test_start_sink_from_args_records_and_closes"),  # 6 s: a sink records to a file
        ("test_dashboard.py", "test_many_joints_are_packed_and_camera_frames_logged"),  # 5-6 s: camera frames
        # The wire fuzz: full-size adversarial frames and mutation properties (fast: the accept-set
        # property, the small-limits fuzz classes and every unit test).
        ("test_reliability_decoder.py", "test_adversarial_frames_decode_in_bounded_steps"),  # 8-11 s
        ("test_reliability_decoder.py", "test_property_mutated_frames_agree_and_never_crash"),  # 3-5 s
        ("test_reliability_decoder.py", "test_property_stepped_decoding_equals_whole"),  # 2.6-3.8 s
        ("test_wire_scan.py", "test_property_mutated_frames_scan_as_they_decode"),  # 5-7 s
        ("test_wire_scan.py", "test_scan_agrees_with_the_decoder_on_every_fuzz_class[default limits]"),  # 4.5-5.6 s
        ("test_wire.py", "test_mutated_frames_only_raise_decode_error"),  # 4.5 s
        # 4-5 s each: a child interpreter imports the package and lists the modules it loaded.
        ("test_core_imports.py", "test_public_api_imports_with_numpy_and_scipy_only"),
        ("test_core_imports.py", "test_the_compiled_kernels_are_imported_only_when_a_guard_may_use_them"),
        ("test_select.py", "test_arbitrary_json_only_ever_raises_value_error"),  # 2.2-3.4 s: a JSON property
        ("test_select.py", "test_arbitrary_chunk_records_only_ever_raise_value_error"),  # 2.5 s: a records property
        ("test_calibrate.py", "test_holdout_coverage_is_at_least_one_minus_alpha_on_exchangeable_data"),  # 2.6-3.6 s
        ("test_sweep.py", "test_sweep_recalibrates_every_pair_and_replays_each_policy"),  # 2.4 s: replays episodes
        ("test_alarm.py", "test_demonstrations_essentially_never_touch_the_hard_tier"),  # 1.7-3.3 s
        ("test_policy_server.py", "test_cli_serves_until_sigterm"),  # 1.4 s: starts the CLI as a process
        # Seconds below: at load average 2-3; tests that mostly wait or repeat a property kept fast.
        ("test_policy_server.py", "test_worker_policies_serve_the_same_chunks_and_spread_over_processes"),  # 0.8 s
        ("test_policy_server.py", "test_pings_are_answered_during_slow_inference"),  # 0.7 s of slow inference
        # Byte compatibility with openpi stays fast (test_bytes_identical_to_openpi_and_cross_decodable).
        ("test_wire.py", "test_array_roundtrip_is_identity"),  # 0.85 s: a property over every dtype
        ("test_wire.py", "test_openpi_packer_instance_matches"),  # 0.8 s: the same property with openpi's Packer
        # Sample dispersion through a real proxy and policy server, with PushT observations (2-3 s each)
        ("test_sample_dispersion.py", "test_a_stochastic_policy_at_four_samples_gives_the_robot_its_one_sample_chunk"),
        ("test_sample_dispersion.py", "test_the_deterministic_expert_has_no_dispersion"),
        ("test_sample_dispersion.py", "test_a_dying_extra_connection_never_breaks_the_robot_session"),
        ("test_sample_dispersion.py", "test_late_samples_are_missing_and_the_robot_waits_at_most_the_bound"),
        ("test_sample_dispersion.py", "test_the_rest_api_refuses_a_contract_with_a_bad_sample_count"),
        ("test_sample_dispersion.py", "test_the_robot_records_the_sample_sets_and_offline_scoring_recomputes_them"),
    }
)

# Files whose tests cross a process or network boundary (servers on loopback, child processes).
INTEGRATION_FILES: frozenset[str] = frozenset(
    {
        "test_aloha_proxy.py",
        "test_cli_signals.py",
        "test_dashboard_browser.py",
        "test_demo_run.py",
        "test_docker.py",
        "test_experiment.py",
        "test_lerobot_through_proxy.py",
        "test_policy_server.py",
        "test_runner.py",
        "test_sample_dispersion.py",
        "test_service_first_chunk.py",
        "test_service_persistence.py",
        "test_service_relay.py",
        "test_service_rest.py",
    }
)

# An unmarked test slower than this is reported at the end of the run (see the module docstring).
FAST_BUDGET_S = 2.0

_slow_unmarked: list[tuple[str, float]] = []
_stale_slow_tests: list[tuple[str, str]] = []


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: takes seconds or needs heavy dependencies; deselect with -m 'not slow'")
    config.addinivalue_line(
        "markers", "integration: crosses a process or network boundary (loopback servers, child processes)"
    )


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    """Leave a ``SLOW_FILES`` file unimported when ``-m`` deselects every slow test anyway.

    Collecting a file imports it, and the slow files import torch, MuJoCo and the lab (~10 s of a
    ``-m "not slow"`` run here); the selection is the same either way.
    """
    if collection_path.name in SLOW_FILES and _deselects_every_slow_test(config.getoption("markexpr")):
        return True
    return None


class _MarkerArguments(Exception):
    """``-m`` matches marker arguments (``slow(reason=...)``): only the tests themselves can say."""


def _has_marks(marks: set[str]) -> Callable[..., bool]:
    """An ``-m`` matcher for a test with exactly these markers."""

    def matcher(name: str, **kwargs: object) -> bool:
        if kwargs:
            raise _MarkerArguments
        return name in marks

    return matcher


def _deselects_every_slow_test(markexpr: str) -> bool:
    """True when ``markexpr`` is false for any test marked slow, whatever its other markers."""
    if not markexpr:
        return False
    try:
        expression = Expression.compile(markexpr)
    except SyntaxError:  # pytest itself reports a malformed -m
        return False
    others = sorted(expression.idents() - {"slow"})
    if len(others) > 8:  # 2**n evaluations; no real -m names that many markers
        return False
    try:
        for bits in itertools.product((False, True), repeat=len(others)):
            marks = {"slow", *(name for name, on in zip(others, bits, strict=True) if on)}
            if expression.evaluate(_has_marks(marks)):
                return False
    except _MarkerArguments:
        return False
    return True


def _test_name(item: pytest.Item) -> str:
    # "test_x[param]" -> "test_x"; methods of test classes keep their own name.
    return item.name.split("[", 1)[0]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    seen: set[tuple[str, str]] = set()
    for item in items:
        file_name = Path(str(item.path)).name
        names = {(file_name, _test_name(item)), (file_name, item.name)}
        seen |= names
        if file_name in SLOW_FILES or names & SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
        if file_name in INTEGRATION_FILES or _uses_loopback_upstream(item):
            item.add_marker(pytest.mark.integration)
    # A test renamed or moved to another file silently loses its entry: name the entries whose file
    # was collected whole but holds no such test.
    if not any("::" in arg for arg in config.args) and not config.getoption("lf", False):
        files = {file_name for file_name, _ in seen}
        _stale_slow_tests.extend(sorted(e for e in SLOW_TESTS - seen if e[0] in files))


def _uses_loopback_upstream(item: pytest.Item) -> bool:
    """True when the test's module imported the loopback policy server of ``upstream_fixtures.py``."""
    module = getattr(item, "module", None)
    if module is None:
        return False
    for value in vars(module).values():
        origin = getattr(value, "__module__", None) or getattr(value, "__name__", None)
        if isinstance(origin, str) and origin.rsplit(".", 1)[-1] == "upstream_fixtures":
            return True
    return False


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    # Setup + call of unmarked tests; teardown rarely matters and would double-count fixtures.
    if report.when in ("setup", "call") and "slow" not in report.keywords and report.duration > FAST_BUDGET_S:
        _slow_unmarked.append((report.nodeid, report.duration))


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter, exitstatus: int, config: pytest.Config) -> None:
    if _stale_slow_tests:
        terminalreporter.write_sep("-", "SLOW_TESTS entries matching no test of their file (update tests/conftest.py)")
        for file_name, name in _stale_slow_tests:
            terminalreporter.write_line(f"{file_name}::{name}")
    if not _slow_unmarked:
        return
    title = f"unmarked tests slower than {FAST_BUDGET_S:.0f} s (mark them slow in tests/conftest.py)"
    terminalreporter.write_sep("-", title)
    for nodeid, duration in sorted(_slow_unmarked, key=lambda x: -x[1]):
        terminalreporter.write_line(f"{duration:6.2f}s  {nodeid}")
