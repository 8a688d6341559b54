"""Policy-side code: the openpi wire codec, policy servers, scripted experts and fault profiles."""
