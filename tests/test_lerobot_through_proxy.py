"""A LeRobot checkpoint behind the proxy, driven by the simulated PushT robot (real env, real client)."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


@pytest.mark.parametrize("kind", ["act", "diffusion"])
def test_pusht_robot_through_the_proxy_to_a_lerobot_policy_server(kind, tmp_path):
    import torch

    torch.set_num_threads(1)
    from safecontract.clients.runfolder import load_episode, read_index
    from safecontract.clients.runner import RunConfig, run
    from safecontract.proxy import Contract
    from safecontract.proxy.service.config import ProxyConfig
    from safecontract.proxy.service.server import ProxyServer
    from safecontract.sim_server.policies import make_policy
    from safecontract.sim_server.policies.lerobot_policy import make_tiny_lerobot_checkpoint
    from safecontract.sim_server.policy_server import PolicyServerThread

    ckpt = make_tiny_lerobot_checkpoint(kind, tmp_path / kind, horizon=8, seed=0)
    contract = Contract.box(lower=[0.0, 0.0], upper=[512.0, 512.0], max_delta=30.0, name="pusht-box")
    cfile = tmp_path / "box.json"
    contract.to_json(cfile)
    token = "lerobot-proxy-token"
    with PolicyServerThread(lambda: make_policy(str(ckpt), horizon=8, seed=0)) as ps:
        assert ps.server.metadata["action_dim"] == 2
        cfg = ProxyConfig(upstream=ps.url, port=0, contract=str(cfile), mode="clip", token=token,
                          db_path=tmp_path / "proxy.db", log_level="warning")
        with ProxyServer(cfg) as proxy:
            records = run(RunConfig(task="pusht", server=proxy.ws_url, episodes=2, seed=3, out=str(tmp_path / "run"),
                                    proxy_api=proxy.http_url, proxy_token=token, task_kwargs={"max_steps": 24}),
                          progress=False)
    index = read_index(tmp_path / "run")
    assert len(records) == 2 and all(r.get("error") is None for r in records), records
    for i, rec in index.items():
        assert rec["steps"] == 24 and rec["safety"]["chunks"] == 3 and rec["outcome_posted"] is True
        arrays = load_episode(tmp_path / "run", i)
        raw, executed = arrays["raw_actions"], arrays["executed_actions"]
        assert raw.shape == executed.shape == (24, 2) and np.isfinite(raw).all()
        # what the robot executed respects the contract; the raw policy output is recorded beside it
        assert np.all((executed >= 0) & (executed <= 512))
        assert np.all(np.abs(np.diff(executed, axis=0)) <= 30.0 + 1e-9)
