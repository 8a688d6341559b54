"""``safecontract train``: LeRobot policies (Diffusion, ACT, state-only VQ-BeT) on a local LeRobotDataset.

``loop.train(TrainOptions)`` trains / resumes; ``configs.make_policy_config`` holds the CPU-sized
configurations; ``checkpoint`` the folder layout; ``evaluate.evaluate_checkpoint`` scores a
checkpoint folder on seeded episodes through ``LeRobotPolicy``.
"""

from safecontract.lab.train.configs import POLICY_KINDS, make_policy_config
from safecontract.lab.train.loop import TrainOptions, train

__all__ = ["POLICY_KINDS", "TrainOptions", "make_policy_config", "train"]
