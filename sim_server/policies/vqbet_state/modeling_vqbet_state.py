"""``VQBeTStatePolicy``: LeRobot's VQ-BeT with the environment state in the image slot.

The model sees per observation step the tokens [env, state, action query], exactly as LeRobot's
VQ-BeT sees [image, state, action query] for one camera: the environment state (B, S, E) is put
at ``OBS_IMAGES`` as (B, S, 1, E) and ``rgb_encoder`` is an MLP E -> hidden -> hidden. The rollout
queues hold ``observation.environment_state`` directly, so callers that fill the queues with
``populate_queues`` (LeRobot's ``select_action``, our ``LeRobotPolicy``) need no special case.
"""

from __future__ import annotations

from collections import deque

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.policies.vqbet.modeling_vqbet import MLP, VQBeTHead, VQBeTModel, VQBeTPolicy
from lerobot.policies.vqbet.vqbet_utils import GPT
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE
from torch import Tensor, nn

from safecontract.sim_server.policies.vqbet_state.configuration_vqbet_state import VQBeTStateConfig


class EnvStateEncoder(nn.Module):
    """(N, E) environment state -> (N, hidden): Linear-ReLU-Linear-ReLU (``feature_dim`` = hidden)."""

    def __init__(self, env_dim: int, hidden: int) -> None:
        super().__init__()
        self.feature_dim = hidden
        self.net = nn.Sequential(nn.Linear(env_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class VQBeTStateModel(VQBeTModel):
    """``VQBeTModel`` whose "camera" is the environment-state encoder (its forward is LeRobot's)."""

    def __init__(self, config: VQBeTStateConfig) -> None:
        nn.Module.__init__(self)  # VQBeTModel.__init__ would build a ResNet from image_features
        self.config = config
        self.rgb_encoder = EnvStateEncoder(config.env_state_feature.shape[0], config.env_encoder_hidden_dim)
        self.num_images = 1
        self.action_token = nn.Parameter(torch.randn(1, 1, config.gpt_input_dim))
        self.state_projector = MLP(config.robot_state_feature.shape[0], hidden_channels=[config.gpt_input_dim])
        self.rgb_feature_projector = MLP(self.rgb_encoder.feature_dim, hidden_channels=[config.gpt_input_dim])
        self.policy = GPT(config)
        self.action_head = VQBeTHead(config)
        # LeRobot counts VQ-VAE steps in a plain int, lost on save: a buffer makes a resumed run
        # finish the VQ-VAE phase at the same step as an uninterrupted one
        vqvae = self.action_head.vqvae_model
        del vqvae.optimized_steps
        vqvae.register_buffer("optimized_steps", torch.tensor(0, dtype=torch.long))
        num_tokens = config.n_action_pred_token + config.n_obs_steps - 1
        self.register_buffer(
            "select_target_actions_indices",
            torch.row_stack([torch.arange(i, i + config.action_chunk_size) for i in range(num_tokens)]),
        )


def _env_as_image(batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """Copy of ``batch`` with ``OBS_IMAGES`` = environment state with a camera axis (..., 1, E)."""
    batch = dict(batch)
    batch[OBS_IMAGES] = batch[OBS_ENV_STATE].unsqueeze(-2)
    return batch


class VQBeTStatePolicy(VQBeTPolicy):
    """LeRobot ``VQBeTPolicy`` on state + environment state (registered type ``vqbet_state``)."""

    config_class = VQBeTStateConfig
    name = "vqbet_state"

    def __init__(self, config: VQBeTStateConfig, **kwargs: object) -> None:
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self.config = config
        self.vqbet = VQBeTStateModel(config)
        self.reset()

    def train(self, mode: bool = True) -> VQBeTStatePolicy:
        """As nn.Module.train, but a discretized VQ-VAE stays frozen in eval mode (as LeRobot leaves it
        after its phase; a reloaded checkpoint would otherwise train its codebook again)."""
        super().train(mode)
        vqvae = self.vqbet.action_head.vqvae_model
        if bool(vqvae.discretized.item()):
            vqvae.eval()
            for param in vqvae.vq_layer.parameters():
                param.requires_grad = False
        return self

    def reset(self) -> None:
        """Clear the observation (state, environment state) and action queues."""
        self._queues = {
            OBS_ENV_STATE: deque(maxlen=self.config.n_obs_steps),
            OBS_STATE: deque(maxlen=self.config.n_obs_steps),
            ACTION: deque(maxlen=self.config.action_chunk_size),
        }

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, action_chunk_size, A) from the filled queues (normalised units)."""
        stacked = {k: torch.stack(list(self._queues[k]), dim=1) for k in (OBS_ENV_STATE, OBS_STATE)}
        return self.vqbet(_env_as_image(stacked), rollout=True)[:, : self.config.action_chunk_size]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor]) -> Tensor:
        """One action per call, predicting a new chunk when the action queue is empty."""
        batch = {k: v for k, v in batch.items() if k != ACTION}
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            self._queues[ACTION].extend(self.predict_action_chunk(batch).transpose(0, 1))
        return self._queues[ACTION].popleft()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Training loss: the VQ-VAE phase first (``n_vqvae_training_steps``), then GPT + heads."""
        batch = _env_as_image(batch)
        if not self.vqbet.action_head.vqvae_model.discretized.item():
            loss, n_codes, n_combinations, recon_l1 = self.vqbet.action_head.discretize(
                self.config.n_vqvae_training_steps, batch[ACTION])
            return loss, {"n_different_codes": n_codes, "n_different_combinations": n_combinations,
                          "recon_l1_error": recon_l1}
        _, loss_dict = self.vqbet(batch, rollout=False)
        return loss_dict.pop("loss"), loss_dict
