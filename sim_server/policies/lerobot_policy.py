"""Serve any LeRobot policy saved with `save_pretrained` (ACT, Diffusion, VQ-BeT, ...) as a ChunkPolicy.

Loading (LeRobot 0.6.1 API): `PreTrainedConfig.from_pretrained(path)` -> `get_policy_class(type)`
(the project's state-only VQ-BeT plugin, type `vqbet_state` in `vqbet_state/`, is registered first)
-> `.from_pretrained(path, config=cfg)`, plus the saved pre/post processors via
`make_pre_post_processors(cfg, pretrained_path=path)` (normalisation lives there, not in the model).
A local folder never touches the network; anything else is passed to LeRobot as a Hub id, which
honours `HF_HUB_OFFLINE=1` (then it fails unless the id is already in the local cache).

Observation mapping (our wire obs -> the policy's `input_features`), per feature key:

1. `key_map[policy_key]` if given, else the same key (e.g. `observation.state`,
   `observation.environment_state`, `observation.images.top`);
2. otherwise an alias: a STATE feature also reads `state` / `agent_pos`, an ENV feature
   `environment_state`, and when the policy has exactly one image feature it reads the single
   image key the observation carries (`observation.image`, `observation.images.*`, `pixels`, `image`).

Images: uint8 HWC (or CHW) -> float32 CHW in [0, 1] (float images are taken as already in [0, 1]);
an image whose size differs from the feature's is resized (bilinear, antialiased) with a one-time
warning. State vectors must have exactly the feature's shape. A `prompt` / `task` string in the
observation is passed as LeRobot's `task` (language-conditioned policies).

Chunks: `predict_action_chunk` on the preprocessed batch (for policies with observation queues,
Diffusion / VQ-BeT, the queues are filled first exactly as their `select_action` does), sliced to
`n_action_steps` where the config has one, unnormalised by the postprocessor: numpy (H, D) float32
in env units. Seeding: `reset(seed)` clears the policy's queues and calls `torch.manual_seed(seed)`
(LeRobot samples from torch's global generator, e.g. Diffusion's initial noise).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.sim_server.policies.base import PolicyInputError, make_metadata

__all__ = ["TINY_KINDS", "LeRobotPolicy", "make_tiny_lerobot_checkpoint"]

log = logging.getLogger(__name__)

_STATE_ALIASES = ("state", "agent_pos")
_ENV_ALIASES = ("environment_state",)
_IMAGE_KEYS = ("observation.image", "pixels", "image")


class LeRobotPolicy:
    """ChunkPolicy around a LeRobot `PreTrainedPolicy` and its processors.

    path_or_id: a folder written by save_pretrained (config.json, model.safetensors,
        policy_preprocessor*.json, policy_postprocessor*.json) or a Hub id.
    horizon: serve only the first `horizon` steps of each chunk (<= the policy's own horizon).
    device: torch device string ("cpu", "cuda", ...); overrides the saved config's device.
    key_map: {policy input key: wire observation key} for observations named differently.
    """

    def __init__(self, path_or_id: str | os.PathLike, *, horizon: int | None = None, device: str = "cpu",
                 key_map: Mapping[str, str] | None = None, seed: int | None = None) -> None:
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        import safecontract.sim_server.policies.vqbet_state  # noqa: F401  (registers type "vqbet_state")

        self._torch = torch
        source = str(path_or_id)
        local = Path(source).expanduser()
        if local.exists():
            if not (local / "config.json").is_file():
                raise ValueError(f"{source!r} is not a LeRobot checkpoint folder (no config.json)")
            source = str(local.resolve())
        try:
            cfg = PreTrainedConfig.from_pretrained(source)
            cfg.device = device
            policy_cls = get_policy_class(cfg.type)
            self.policy = policy_cls.from_pretrained(source, config=cfg)
            self.preprocessor, self.postprocessor = make_pre_post_processors(
                cfg, pretrained_path=source,
                preprocessor_overrides={"device_processor": {"device": device}},
            )
        except (OSError, ValueError, ImportError) as exc:
            offline = os.environ.get("HF_HUB_OFFLINE", "") not in ("", "0")
            hint = " (HF_HUB_OFFLINE is set: only local folders and cached Hub ids load)" if offline else ""
            raise ValueError(f"cannot load LeRobot policy {str(path_or_id)!r}: {exc}{hint}") from exc
        self.policy.eval()
        self.config = cfg
        self.source = source
        self.key_map = dict(key_map or {})
        self._warned_resize: set[str] = set()

        actions = cfg.output_features.get("action")
        if actions is None or len(actions.shape) != 1:
            raise ValueError(f"LeRobot policy {source!r} has no 1-D 'action' output feature")
        self.action_dim = int(actions.shape[0])
        native = (getattr(cfg, "n_action_steps", None) or getattr(cfg, "action_chunk_size", None)
                  or getattr(cfg, "chunk_size", None))
        if native is None:
            raise ValueError(f"cannot tell the chunk length of LeRobot policy type {cfg.type!r}")
        self._native_horizon = int(native)
        if horizon is not None and not 1 <= int(horizon) <= self._native_horizon:
            raise ValueError(f"horizon must be in [1, {self._native_horizon}] for this checkpoint, got {horizon}")
        self.horizon = int(horizon) if horizon is not None else self._native_horizon
        self.features = dict(cfg.input_features)
        self.image_keys = [k for k, f in self.features.items() if f.type.name == "VISUAL"]
        self.metadata = make_metadata(
            f"lerobot-{cfg.type}", self.action_dim, self.horizon, list(self.features),
            source=source, lerobot_type=cfg.type,
            n_obs_steps=int(getattr(cfg, "n_obs_steps", 1)),
            input_shapes={k: list(f.shape) for k, f in self.features.items()},
            kind="lerobot",
        )
        self.reset(seed)

    # ------------------------------------------------------------------------------ protocol

    def reset(self, seed: int | None = None) -> None:
        """New episode: clear the policy's queues; seed torch's global generator if `seed` given."""
        self.policy.reset()
        if seed is not None:
            self._torch.manual_seed(int(seed))

    def infer(self, obs: dict) -> np.ndarray:
        """(H, D) float32 chunk in env units for one wire observation."""
        torch = self._torch
        batch = self._to_batch(obs)
        with torch.inference_mode():
            batch = self.preprocessor(batch)
            batch.pop("action", None)  # the preprocessor adds action=None; the queues reject it
            chunk = self._predict(batch)
            chunk = self.postprocessor(chunk)
        arr = chunk.detach().to("cpu", torch.float32).numpy()
        if arr.ndim != 3 or arr.shape[0] != 1 or arr.shape[2] != self.action_dim:
            raise RuntimeError(f"LeRobot policy returned shape {tuple(arr.shape)}, expected (1, H, {self.action_dim})")
        if arr.shape[1] < self.horizon:
            raise RuntimeError(f"LeRobot policy returned {arr.shape[1]} steps, fewer than horizon {self.horizon}")
        return np.ascontiguousarray(arr[0, : self.horizon])

    # ------------------------------------------------------------------------------ internals

    def _predict(self, batch: dict) -> Any:
        from lerobot.policies.utils import populate_queues
        from lerobot.utils.constants import OBS_IMAGES

        policy, cfg = self.policy, self.config
        queues = getattr(policy, "_queues", None)
        if isinstance(queues, dict):
            # Diffusion / VQ-BeT keep n_obs_steps of history: fill it as select_action does
            # (images stacked into OBS_IMAGES first), then predict from the queues.
            batch = dict(batch)
            if cfg.image_features:
                batch[OBS_IMAGES] = self._torch.stack([batch[k] for k in cfg.image_features], dim=-4)
            policy._queues = populate_queues(queues, batch)
        chunk = policy.predict_action_chunk(batch)
        n_steps = getattr(cfg, "n_action_steps", None)
        return chunk[:, :n_steps] if n_steps else chunk

    def _lookup(self, obs: Mapping[str, Any], key: str, feature: Any) -> Any:
        if key in self.key_map:
            name = self.key_map[key]
            if name not in obs:
                raise PolicyInputError(f"observation lacks {name!r} (mapped to {key!r})")
            return obs[name]
        if key in obs:
            return obs[key]
        kind = feature.type.name
        aliases: tuple[str, ...] = ()
        if kind == "STATE":
            aliases = _STATE_ALIASES
        elif kind == "ENV":
            aliases = _ENV_ALIASES
        elif kind == "VISUAL" and len(self.image_keys) == 1:
            found = [k for k in obs if k in _IMAGE_KEYS or k.startswith("observation.images.")]
            if len(found) == 1:
                return obs[found[0]]
        for alias in aliases:
            if alias in obs:
                return obs[alias]
        raise PolicyInputError(f"observation lacks {key!r} (keys: {sorted(map(str, obs))})")

    def _to_batch(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        torch = self._torch
        batch: dict[str, Any] = {}
        for key, feature in self.features.items():
            value = self._lookup(obs, key, feature)
            if feature.type.name == "VISUAL":
                batch[key] = self._image(key, value, tuple(feature.shape))
            else:
                arr = np.asarray(value)
                if arr.dtype.kind not in "biuf":
                    raise PolicyInputError(f"{key!r} must be numeric, got dtype {arr.dtype}")
                arr = arr.astype(np.float32).reshape(-1) if arr.ndim <= 1 else arr.astype(np.float32)
                if arr.shape != tuple(feature.shape):
                    raise PolicyInputError(f"{key!r} has shape {arr.shape}, expected {tuple(feature.shape)}")
                batch[key] = torch.from_numpy(arr.copy())[None]
        prompt = obs.get("prompt", obs.get("task"))
        if isinstance(prompt, str):
            batch["task"] = [prompt]
        return batch

    def _image(self, key: str, value: Any, shape: tuple[int, ...]) -> Any:
        torch = self._torch
        arr = np.asarray(value)
        if arr.ndim != 3 or arr.dtype.kind not in "uf":
            raise PolicyInputError(f"{key!r} must be an (H, W, C) or (C, H, W) image, got {arr.shape} {arr.dtype}")
        channels = shape[0]
        if arr.shape[-1] == channels and arr.shape[0] != channels:
            arr = np.moveaxis(arr, -1, 0)  # HWC -> CHW
        if arr.shape[0] != channels:
            raise PolicyInputError(f"{key!r} has shape {arr.shape}, expected {channels} channels")
        img = torch.from_numpy(np.ascontiguousarray(arr).astype(np.float32))
        if arr.dtype.kind == "u":
            img = img / 255.0
        img = img[None]
        if tuple(img.shape[-2:]) != tuple(shape[1:]):
            if key not in self._warned_resize:
                log.warning("resizing %r from %s to %s for the policy", key, tuple(img.shape[-2:]), tuple(shape[1:]))
                self._warned_resize.add(key)
            img = torch.nn.functional.interpolate(img, size=tuple(shape[1:]), mode="bilinear",
                                                  antialias=True, align_corners=False)
        return img


# ---------------------------------------------------------------------------------- tiny models

TINY_KINDS = ("act", "diffusion", "vqbet")


def make_tiny_lerobot_checkpoint(kind: str, path: str | os.PathLike, *, action_dim: int = 2,
                                 state_dim: int = 2, env_dim: int = 16,
                                 image_shape: tuple[int, int, int] = (3, 96, 96),
                                 horizon: int | None = None, seed: int = 0,
                                 action_range: tuple[float, float] = (0.0, 512.0)) -> Path:
    """Write a small random-weight LeRobot checkpoint (model + pre/post processors) to `path`.

    PushT-like features by default: ACT and Diffusion read `observation.state` (state_dim) and
    `observation.environment_state` (env_dim); VQ-BeT (which needs exactly one image) reads
    `observation.state` and `observation.image` (image_shape, CHW). Normalisation stats put actions
    and states in `action_range` (env units), so served chunks are in that scale. Measured sizes:
    ACT 0.17 M params / 0.7 MB, Diffusion 0.29 M / 1.2 MB (4 DDPM inference steps), VQ-BeT 11.3 M /
    47 MB (a random resnet18 backbone: the only backbone family LeRobot offers).
    No download: `pretrained_backbone_weights=None`. `horizon` sets ACT's chunk (default 10),
    Diffusion's n_action_steps (default 8, horizon 16) and VQ-BeT's action_chunk_size (default 5).
    Returns the folder.
    """
    import torch
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors

    if kind not in TINY_KINDS:
        raise ValueError(f"kind must be one of {TINY_KINDS}, got {kind!r}")
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    lo, hi = float(action_range[0]), float(action_range[1])
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)

    def vec_stats(dim: int) -> dict[str, Any]:
        return {"mean": torch.full((dim,), mid), "std": torch.full((dim,), half / 2),
                "min": torch.full((dim,), lo), "max": torch.full((dim,), hi)}

    state = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    output = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))}
    stats: dict[str, dict[str, Any]] = {"observation.state": vec_stats(state_dim), "action": vec_stats(action_dim)}
    common = {"device": "cpu", "push_to_hub": False}
    if kind in ("act", "diffusion"):
        inputs = {"observation.state": state,
                  "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(env_dim,))}
        stats["observation.environment_state"] = vec_stats(env_dim)
    else:
        inputs = {"observation.state": state,
                  "observation.image": PolicyFeature(type=FeatureType.VISUAL, shape=tuple(image_shape))}
        c = image_shape[0]
        stats["observation.image"] = {"mean": torch.full((c, 1, 1), 0.5), "std": torch.full((c, 1, 1), 0.25),
                                      "min": torch.zeros((c, 1, 1)), "max": torch.ones((c, 1, 1))}

    if kind == "act":
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy

        h = horizon or 10
        cfg = ACTConfig(input_features=inputs, output_features=output, chunk_size=h, n_action_steps=h,
                        dim_model=64, n_heads=2, dim_feedforward=256, n_encoder_layers=1,
                        n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=8,
                        pretrained_backbone_weights=None,
                        normalization_mapping={"VISUAL": NormalizationMode.MEAN_STD,
                                               "STATE": NormalizationMode.MEAN_STD,
                                               "ENV": NormalizationMode.MEAN_STD,
                                               "ACTION": NormalizationMode.MEAN_STD},
                        **common)
        policy = ACTPolicy(cfg)
    elif kind == "diffusion":
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

        n_act = horizon or 8
        cfg = DiffusionConfig(input_features=inputs, output_features=output, n_obs_steps=2, horizon=16,
                              n_action_steps=n_act, down_dims=(32, 64), diffusion_step_embed_dim=32,
                              n_groups=8, num_inference_steps=4, pretrained_backbone_weights=None,
                              normalization_mapping={"VISUAL": NormalizationMode.MEAN_STD,
                                                     "STATE": NormalizationMode.MIN_MAX,
                                                     "ENV": NormalizationMode.MIN_MAX,
                                                     "ACTION": NormalizationMode.MIN_MAX},
                              **common)
        policy = DiffusionPolicy(cfg)
    else:
        from lerobot.policies.vqbet.configuration_vqbet import VQBeTConfig
        from lerobot.policies.vqbet.modeling_vqbet import VQBeTPolicy

        crop = (min(84, image_shape[1]), min(84, image_shape[2]))
        cfg = VQBeTConfig(input_features=inputs, output_features=output, action_chunk_size=horizon or 5,
                          crop_shape=crop, pretrained_backbone_weights=None, spatial_softmax_num_keypoints=16,
                          vqvae_n_embed=8, vqvae_embedding_dim=32, vqvae_enc_hidden_dim=32,
                          gpt_n_layer=2, gpt_n_head=2, gpt_hidden_dim=64, gpt_input_dim=64,
                          gpt_output_dim=64, **common)
        policy = VQBeTPolicy(cfg)

    preprocessor, postprocessor = make_pre_post_processors(cfg, dataset_stats=stats)
    policy.save_pretrained(out)
    preprocessor.save_pretrained(out)
    postprocessor.save_pretrained(out)
    return out
