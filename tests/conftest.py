"""Test markers: ``slow`` and ``integration``, applied here by file and by test name.

    pytest -m "not slow"            the fast subset: core and unit tests, plus fast loopback service tests
    pytest -m "not integration"     only tests that stay inside one process and start no server
    pytest                          everything (what ./dev test and .ci/run run)

The markers are applied in ``pytest_collection_modifyitems`` from the tables below, so test files
need no decorators and can be moved or split freely (matching is by file name and test function
name, without the parameter suffix).

- ``slow``: the test (or its file's fixtures) runs a simulator episode, loads torch/LeRobot, starts a
  browser, Docker tooling, a process stack or an experiment, or took more than about 2 s on the
  project's 2-core machine (``--durations``).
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

from pathlib import Path

import pytest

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
        "test_train.py",  # trains tiny LeRobot policies, a subprocess, PushT episodes (~45 s)
        "test_service_persistence.py",
        # Real servers in child processes, retry loops and deadlines measured in seconds:
        "test_service_openpi_exact.py",
        "test_service_openvla.py",
        "test_reliability_holds.py",
        "test_reliability_isolation.py",
        "test_reliability_durability.py",
        "test_reliability_openapi.py",
        # The first test in a fresh clone compiles the numba kernels (15-25 s; cached afterwards).
        "test_kernels.py",
    }
)

# Single slow tests in otherwise fast files: (file name, test function name).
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
        ("test_stats.py", "test_bootstrap_ci_seeded_and_consistent_with_a_loop"),  # 2.4 s: a Python-loop reference
        ("test_service_relay.py", "test_proxy_answers_robot_pings_while_waiting_on_the_upstream"),  # 2.3 s of waiting
        ("test_service_relay.py", "test_cli_refuses_a_missing_contract_file"),  # 2.2 s: starts the CLI as a process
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
        "test_service_first_chunk.py",
        "test_service_persistence.py",
        "test_service_relay.py",
        "test_service_rest.py",
    }
)

# An unmarked test slower than this is reported at the end of the run (see the module docstring).
FAST_BUDGET_S = 2.0

_slow_unmarked: list[tuple[str, float]] = []


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: takes seconds or needs heavy dependencies; deselect with -m 'not slow'")
    config.addinivalue_line(
        "markers", "integration: crosses a process or network boundary (loopback servers, child processes)"
    )


def _test_name(item: pytest.Item) -> str:
    # "test_x[param]" -> "test_x"; methods of test classes keep their own name.
    return item.name.split("[", 1)[0]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        file_name = Path(str(item.path)).name
        if file_name in SLOW_FILES or (file_name, _test_name(item)) in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
        if file_name in INTEGRATION_FILES or _uses_loopback_upstream(item):
            item.add_marker(pytest.mark.integration)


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
    if not _slow_unmarked:
        return
    title = f"unmarked tests slower than {FAST_BUDGET_S:.0f} s (mark them slow in tests/conftest.py)"
    terminalreporter.write_sep("-", title)
    for nodeid, duration in sorted(_slow_unmarked, key=lambda x: -x[1]):
        terminalreporter.write_line(f"{duration:6.2f}s  {nodeid}")
