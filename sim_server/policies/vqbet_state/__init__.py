"""State-only VQ-BeT as a LeRobot policy plugin (type ``"vqbet_state"``).

LeRobot 0.6's VQ-BeT insists on exactly one image and has no ``environment_state`` input. This
variant feeds ``observation.environment_state`` (e.g. PushT's 16 keypoint coordinates) through the
image slot with a small MLP encoder in place of the ResNet; everything else (residual VQ-VAE,
GPT, bin/offset heads, losses, optimizer groups) is LeRobot's own code.

Importing this package registers the config with LeRobot's ``PreTrainedConfig`` registry, after
which LeRobot's own factory resolves it by naming convention (``configuration_vqbet_state`` ->
``modeling_vqbet_state.VQBeTStatePolicy`` / ``processor_vqbet_state``), so a ``save_pretrained``
folder with ``"type": "vqbet_state"`` loads like any built-in policy. ``LeRobotPolicy`` imports
it, so ``safecontract policy-server FOLDER`` serves such checkpoints with no manual step.
"""

from safecontract.sim_server.policies.vqbet_state.configuration_vqbet_state import VQBeTStateConfig

__all__ = ["VQBeTStateConfig"]
