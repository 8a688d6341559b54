"""ALOHA through the proxy: recorded expert demos -> 14-D contract inside the MJCF limits -> a seeded
TransferCube episode with the scripted expert, through a real proxy, with the real openpi client."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


@pytest.fixture(scope="module")
def aloha_demos() -> list[np.ndarray]:
    from safecontract.clients.tasks import make_task
    from safecontract.lab.demos import rollout_local
    from safecontract.sim_server.policies import make_policy

    episodes = []
    for seed in range(2000, 2006):
        task = make_task("aloha-transfer-cube")
        try:
            ep = rollout_local(task, make_policy("aloha-expert", horizon=10), seed)
        finally:
            task.close()
        assert ep.success, f"expert demo seed {seed} failed"
        episodes.append(ep.actions)
    return episodes


def test_aloha_calibration_stays_inside_the_mjcf_joint_limits(aloha_demos):
    from safecontract.clients.robot_profile import aloha_robot_profile
    from safecontract.proxy.guard import calibrate_contract

    profile = aloha_robot_profile("transfer-cube")
    lower, upper = np.asarray(profile["lower"]), np.asarray(profile["upper"])
    contract, report = calibrate_contract(aloha_demos, alpha=0.05, seed=0, envelope=(lower, upper),
                                          joint_names=profile["joint_names"], name="aloha")
    assert contract.dim == 14 and list(contract.joint_names) == profile["joint_names"]
    assert np.all(contract.lower >= lower) and np.all(contract.upper <= upper)
    d = report.to_dict()
    assert 0.0 < d["coverage_all"] <= 1.0 and len(d["coverage_per_joint"]) == 14
    assert "coverage" in report.format_table() or "cov" in report.format_table()
    # The grippers' calibrated range is capped by the [0, 1] command range of the MJCF-derived profile.
    assert contract.lower[6] >= 0.0 and contract.upper[13] <= 1.0


def test_a_seeded_transfer_cube_episode_succeeds_through_the_proxy(aloha_demos, tmp_path):
    from safecontract.clients.robot_profile import aloha_robot_profile
    from safecontract.clients.runfolder import load_episode, read_index
    from safecontract.clients.runner import RunConfig, run
    from safecontract.proxy.guard import calibrate_contract
    from safecontract.proxy.service.config import ProxyConfig
    from safecontract.proxy.service.server import ProxyServer
    from safecontract.sim_server.policies import make_policy
    from safecontract.sim_server.policy_server import PolicyServerThread

    profile = aloha_robot_profile("transfer-cube")
    contract, _ = calibrate_contract(aloha_demos, alpha=0.05, seed=0, name="aloha",
                                     envelope=(np.asarray(profile["lower"]), np.asarray(profile["upper"])))
    cfile = tmp_path / "aloha.json"
    contract.to_json(cfile)
    token = "aloha-test-token"
    with PolicyServerThread(lambda: make_policy("aloha-expert", horizon=10)) as policy_server:
        cfg = ProxyConfig(upstream=policy_server.url, port=0, contract=str(cfile), mode="clip",
                          token=token, db_path=tmp_path / "proxy.db", log_level="warning")
        with ProxyServer(cfg) as proxy:
            records = run(RunConfig(task="aloha-transfer-cube", server=proxy.ws_url, episodes=1, seed=7,
                                    out=str(tmp_path / "run"), proxy_api=proxy.http_url, proxy_token=token),
                          progress=False)
    rec = records[0]
    assert rec.get("error") is None and rec["success"] is True, json.dumps(rec)[:2000]
    assert rec["outcome_posted"] is True and rec["safety"]["chunks"] >= 19
    arrays = load_episode(tmp_path / "run", read_index(tmp_path / "run")[0]["index"])
    executed = arrays["executed_actions"]
    assert executed.shape[1] == 14
    assert np.all(executed >= contract.lower - 1e-12) and np.all(executed <= contract.upper + 1e-12)
