"""LeRobot checkpoints (tiny random ACT, Diffusion, VQ-BeT) served through the policy server and
queried with the real openpi client. No downloads: random weights, pretrained_backbone_weights=None."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from safecontract.sim_server.policies import make_policy
from safecontract.sim_server.policies.base import PolicyInputError
from safecontract.sim_server.policies.lerobot_policy import TINY_KINDS, LeRobotPolicy, make_tiny_lerobot_checkpoint
from safecontract.sim_server.policy_server import PolicyServerThread

torch.set_num_threads(1)

# openpi-client 0.1.2 calls websockets' connect() without a context manager (protocols.md §1.1).
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

HORIZON = {"act": 10, "diffusion": 8, "vqbet": 5}  # the tiny checkpoints' served chunk lengths


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("lerobot")
    return {kind: make_tiny_lerobot_checkpoint(kind, root / kind, seed=0) for kind in TINY_KINDS}


def _obs(step: int = 0, image_hw: tuple[int, int] = (96, 96)) -> dict:
    rng = np.random.default_rng(step)
    return {
        "observation.state": rng.uniform(0, 512, 2),
        "observation.environment_state": rng.uniform(0, 512, 16),
        "observation.image": rng.integers(0, 256, (*image_hw, 3), dtype=np.uint8),
    }


def _episode(url: str, seed: int, n: int = 3) -> np.ndarray:
    client = WebsocketClientPolicy(url)  # one connection per episode, like the sim robots
    chunks = []
    for i in range(n):
        obs = _obs(i)
        if i == 0:
            obs.update(reset=True, seed=seed)
        chunks.append(client.infer(obs)["actions"])
    client._ws.close()
    return np.stack(chunks)


def test_checkpoint_folder_layout(checkpoints: dict[str, Path]) -> None:
    for path in checkpoints.values():
        names = {p.name for p in path.iterdir()}
        assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= names


@pytest.mark.parametrize("kind", TINY_KINDS)
def test_serve_lerobot_checkpoint_through_openpi_client(kind: str, checkpoints: dict[str, Path]) -> None:
    policy = make_policy(str(checkpoints[kind]))
    h = HORIZON[kind]
    with PolicyServerThread(policy) as srv:
        meta = WebsocketClientPolicy(srv.url).get_server_metadata()
        assert meta["policy"] == f"lerobot-{kind}" and meta["lerobot_type"] == kind
        assert meta["action_dim"] == 2 and meta["action_horizon"] == h
        assert "observation.state" in meta["obs_keys"]
        a = _episode(srv.url, seed=3)
        b = _episode(srv.url, seed=3)
    assert a.shape == (3, h, 2) and a.dtype == np.float32
    assert np.isfinite(a).all()
    assert np.array_equal(a, b)  # same seed and observations -> identical chunks
    # Unnormalised by the postprocessor: random weights still land in env units (pixels), not [-1, 1].
    assert np.abs(a).max() > 5.0


def test_diffusion_seed_changes_the_sampled_chunk(checkpoints: dict[str, Path]) -> None:
    policy = LeRobotPolicy(checkpoints["diffusion"])
    policy.reset(1)
    first = policy.infer(_obs())
    policy.reset(2)
    assert not np.array_equal(first, policy.infer(_obs()))
    policy.reset(1)
    assert np.array_equal(first, policy.infer(_obs()))


def test_observation_mapping_aliases_resize_and_errors(checkpoints: dict[str, Path]) -> None:
    vqbet = LeRobotPolicy(checkpoints["vqbet"])
    obs = _obs()
    vqbet.reset(0)
    want = vqbet.infer(obs)
    # gym-style names: agent_pos for the state, pixels for the single image; CHW layout accepted.
    vqbet.reset(0)
    alias = {"agent_pos": obs["observation.state"], "pixels": np.moveaxis(obs["observation.image"], -1, 0)}
    assert np.array_equal(vqbet.infer(alias), want)
    # A 64x64 camera is resized to the feature's 96x96.
    vqbet.reset(0)
    assert vqbet.infer(_obs(image_hw=(64, 64))).shape == (5, 2)
    with pytest.raises(PolicyInputError, match=r"observation.image"):
        vqbet.infer({"observation.state": obs["observation.state"]})
    act = LeRobotPolicy(checkpoints["act"], horizon=4,
                        key_map={"observation.environment_state": "keypoints"})
    assert act.metadata["action_horizon"] == 4
    chunk = act.infer({"observation.state": obs["observation.state"],
                       "keypoints": obs["observation.environment_state"]})
    assert chunk.shape == (4, 2)
    with pytest.raises(PolicyInputError, match="shape"):
        act.infer({"observation.state": np.zeros(3), "keypoints": np.zeros(16)})
    with pytest.raises(ValueError, match="horizon"):
        LeRobotPolicy(checkpoints["act"], horizon=11)


def test_lerobot_policy_with_faults_and_bad_observation_over_the_wire(checkpoints: dict[str, Path]) -> None:
    policy = make_policy(f"{checkpoints['act']}+quantize:step=8", seed=0)
    with PolicyServerThread(policy) as srv:
        client = WebsocketClientPolicy(srv.url)
        assert client.get_server_metadata()["policy"] == "lerobot-act+quantize:step=8"
        actions = client.infer(_obs())["actions"]
        assert np.allclose(actions / 8.0, np.round(actions / 8.0))
        with pytest.raises(RuntimeError, match="bad observation: observation lacks"):
            client.infer({"observation.state": np.zeros(2)})


def test_not_a_checkpoint_and_offline_hub_id(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match=r"no config.json"):
        make_policy(str(tmp_path))
    import huggingface_hub.constants

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(ValueError, match="cannot load LeRobot policy"):
        make_policy("safecontract-test/definitely-not-cached")
