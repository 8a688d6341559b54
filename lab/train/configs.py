"""CPU-sized LeRobot policy configurations for ``safecontract train`` (state-only PushT and alike).

Sizes come from the feasibility probe in ``docs/design/learned_policies.md`` (2 shared cores):

* ``diffusion``: n_obs_steps 2, horizon 16, 4 actions executed per chunk (the probe: 4 beat 8,
  coverage 0.70-0.73 vs 0.59 at 25 min), U-Net down_dims (64, 128, 256), DDIM with 10 inference
  steps (100 training timesteps); ~4.5 M params.
* ``act``: chunk 20, 10 executed, dim 128, 4 heads, ff 512, 2 encoder / 1 decoder / 1 VAE layers,
  latent 16; ~0.9 M params. lr 1e-4 (LeRobot's 1e-5 preset is for a pretrained ResNet backbone).
* ``vqbet``: the state-only VQ-BeT of ``sim_server/policies/vqbet_state`` (LeRobot's own refuses
  input without exactly one image): n_obs_steps 5, chunk 5, GPT 4 x 128, codebook 16, 1,500
  VQ-VAE steps; ~1 M params.

``tiny=True`` shrinks each to a few hundred thousand parameters for tests (seconds per step on one
thread). All normalise state, environment state and action to [-1, 1] (MIN_MAX) except ACT
(MEAN_STD, its preset); the environment state is named explicitly (LeRobot's Diffusion and VQ-BeT
mappings have no ENV entry, which leaves it in raw units).
"""

from __future__ import annotations

from typing import Any

POLICY_KINDS = ("diffusion", "act", "vqbet")


def make_policy_config(kind: str, input_features: dict[str, Any], output_features: dict[str, Any], *,
                       tiny: bool = False, **overrides: Any) -> Any:
    """A LeRobot ``PreTrainedConfig`` for ``kind`` on these features (CPU, no pretrained weights).

    input_features / output_features: {key: PolicyFeature} (``dataset_to_policy_features``).
    overrides: any config field, applied last (e.g. ``n_action_steps=8``).
    """
    if kind not in POLICY_KINDS:
        raise ValueError(f"policy must be one of {POLICY_KINDS}, got {kind!r}")
    common: dict[str, Any] = {"input_features": input_features, "output_features": output_features,
                              "device": "cpu", "push_to_hub": False}
    from lerobot.configs.types import NormalizationMode

    if kind == "diffusion":
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

        kw: dict[str, Any] = {
            # LeRobot's default mapping has no ENV entry: the keypoints (px) would enter unnormalised
            # (measured: mean max coverage 0.12 after 4,000 steps, against 0.59 in the probe)
            "normalization_mapping": {"VISUAL": NormalizationMode.MEAN_STD, "STATE": NormalizationMode.MIN_MAX,
                                      "ENV": NormalizationMode.MIN_MAX, "ACTION": NormalizationMode.MIN_MAX},
            "n_obs_steps": 2, "horizon": 16, "n_action_steps": 4,
                              "down_dims": (64, 128, 256), "diffusion_step_embed_dim": 128,
                              "noise_scheduler_type": "DDIM", "num_train_timesteps": 100,
                              "num_inference_steps": 10, "pretrained_backbone_weights": None}
        if tiny:
            kw.update(down_dims=(16, 32), diffusion_step_embed_dim=16, n_groups=4, num_inference_steps=2)
        kw.update(overrides)
        # LeRobot's rule (frames whose action window would run past the episode end are not sampled)
        kw.setdefault("drop_n_last_frames", kw["horizon"] - kw["n_action_steps"] - kw["n_obs_steps"] + 1)
        return DiffusionConfig(**common, **kw)
    if kind == "act":
        from lerobot.policies.act.configuration_act import ACTConfig

        kw = {"chunk_size": 20, "n_action_steps": 10, "dim_model": 128, "n_heads": 4, "dim_feedforward": 512,
              "n_encoder_layers": 2, "n_decoder_layers": 1, "n_vae_encoder_layers": 1, "latent_dim": 16,
              "pretrained_backbone_weights": None, "optimizer_lr": 1e-4,
              "normalization_mapping": {"VISUAL": NormalizationMode.MEAN_STD, "STATE": NormalizationMode.MEAN_STD,
                                        "ENV": NormalizationMode.MEAN_STD, "ACTION": NormalizationMode.MEAN_STD}}
        if tiny:
            kw.update(chunk_size=8, n_action_steps=4, dim_model=32, n_heads=2, dim_feedforward=64,
                      n_encoder_layers=1, latent_dim=4)
        kw.update(overrides)
        return ACTConfig(**common, **kw)
    from safecontract.sim_server.policies.vqbet_state.configuration_vqbet_state import VQBeTStateConfig

    kw = {"n_obs_steps": 5, "n_action_pred_token": 3, "action_chunk_size": 5, "gpt_n_layer": 4, "gpt_n_head": 4,
          "gpt_hidden_dim": 128, "gpt_input_dim": 128, "gpt_output_dim": 128, "vqvae_n_embed": 16,
          "vqvae_embedding_dim": 64, "vqvae_enc_hidden_dim": 64, "n_vqvae_training_steps": 1500,
          "env_encoder_hidden_dim": 128, "optimizer_lr": 1e-4}
    if tiny:
        kw.update(n_obs_steps=2, n_action_pred_token=2, action_chunk_size=2, gpt_n_layer=1, gpt_n_head=2,
                  gpt_hidden_dim=32, gpt_input_dim=32, gpt_output_dim=32, vqvae_n_embed=4,
                  vqvae_embedding_dim=16, vqvae_enc_hidden_dim=16, n_vqvae_training_steps=2,
                  env_encoder_hidden_dim=32)
    kw.update(overrides)
    return VQBeTStateConfig(**common, **kw)
