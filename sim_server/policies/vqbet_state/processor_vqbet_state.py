"""Pre/post processors of ``vqbet_state``: LeRobot's defaults (normalise, batch, device; unnormalise)."""

from __future__ import annotations

from typing import Any

from lerobot.processor import make_default_pre_post_processors

from safecontract.sim_server.policies.vqbet_state.configuration_vqbet_state import VQBeTStateConfig


def make_vqbet_state_pre_post_processors(config: VQBeTStateConfig,
                                         dataset_stats: dict[str, dict[str, Any]] | None = None) -> tuple[Any, Any]:
    """The same pipelines as LeRobot's VQ-BeT (its factory is ``make_default_pre_post_processors`` too)."""
    return make_default_pre_post_processors(config, dataset_stats)
