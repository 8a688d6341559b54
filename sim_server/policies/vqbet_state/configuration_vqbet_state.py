"""``VQBeTStateConfig``: LeRobot's VQ-BeT config for a state + environment-state input (no image)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.policies.vqbet.configuration_vqbet import VQBeTConfig


@PreTrainedConfig.register_subclass("vqbet_state")
@dataclass
class VQBeTStateConfig(VQBeTConfig):
    """VQ-BeT without images: ``observation.state`` + ``observation.environment_state`` -> ``action``.

    env_encoder_hidden_dim: width of the 2-layer MLP that encodes the environment state (in place of
    the ResNet + spatial softmax; its output has the same width). Normalisation: MIN_MAX for state,
    environment state and action (the environment state is not normalised by LeRobot's VQ-BeT
    mapping, which has no ENV entry).
    """

    env_encoder_hidden_dim: int = 128
    pretrained_backbone_weights: str | None = None
    crop_shape: tuple[int, int] | None = None
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    def validate_features(self) -> None:
        if self.image_features:
            raise ValueError("vqbet_state takes no images; use LeRobot's 'vqbet' for image input")
        if self.env_state_feature is None or self.robot_state_feature is None:
            raise ValueError("vqbet_state needs 'observation.state' and 'observation.environment_state' inputs")
