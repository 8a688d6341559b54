"""The policy side: openpi-protocol policy servers, scripted experts, fault profiles and LeRobot checkpoints."""
