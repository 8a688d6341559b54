"""The training loop of ``safecontract train``: LeRobot policies on a local LeRobotDataset, on a CPU.

Our own loop (not ``lerobot-train``: that one evaluates in LeRobot's gym envs, not through the
project's policy path, and pulls in accelerate / hub plumbing), built from LeRobot's pieces:
``LeRobotDataset`` with the config's ``delta_timestamps`` (batches gathered in memory by
``data.FrameBatches`` with LeRobot's padding semantics, 20x faster here), ``EpisodeAwareSampler`` (shuffled per
epoch from ``(seed, epoch)``, so the data order is a pure function of the step),
``make_pre_post_processors`` with the dataset's stats, the policy's optimizer preset, a linear
warmup then a constant learning rate (an open-ended ladder has no "total steps" for a cosine), and
on request (``decay_steps``) a half-cosine decay to zero over the last steps before ``steps`` (a
resumed run may add one: the schedule is a function of the options, not saved state).

Determinism: one torch thread by default; torch / numpy / python RNG states are saved with every
checkpoint and restored around each evaluation (``LeRobotPolicy.reset`` seeds torch's global
generator), so a run resumed from checkpoint N continues exactly as the uninterrupted run would
(the test checks identical parameters). SIGTERM / Ctrl-C write a checkpoint at the current step
before exiting (repeated signals do not interrupt it), and periodic checkpoints bound what a hard
kill loses to one interval.

Logs in ``out``: ``train.jsonl`` (step, loss, lr, steps/s over the window excluding evaluation),
``eval.jsonl`` (step, success rate, mean max coverage, per-episode records), ``run.json`` (options).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from safecontract.lab.train.checkpoint import (
    load_training_state,
    resumable_checkpoints,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from safecontract.lab.train.configs import make_policy_config


@dataclass
class TrainOptions:
    """What ``safecontract train`` runs. Steps count optimizer updates; ``steps`` is the total target."""

    dataset: Path
    policy: str
    out: Path
    steps: int = 100_000
    seed: int = 0
    batch_size: int = 64
    lr: float | None = None  # None: the policy's preset (1e-4 for all three configs here)
    warmup_steps: int = 500
    decay_steps: int = 0  # > 0: the LR falls to 0 along a half cosine over the last decay_steps before steps
    checkpoint_every: int = 1000
    eval_every: int = 2000  # 0: never
    eval_episodes: int = 20
    eval_seed: int = 0  # evaluation seeds eval_seed .. eval_seed + eval_episodes - 1
    eval_task: str = "pusht"
    eval_exec_steps: int | None = None  # None: the checkpoint's served chunk (n_action_steps)
    log_every: int = 50
    keep_state: int = 2  # newest checkpoints that keep their optimizer state
    resume: bool = False
    threads: int = 1
    tiny: bool = False  # test-sized models
    overrides: dict[str, Any] = field(default_factory=dict)  # policy config fields
    # observation history spacing in frames: the served path sees one observation per executed chunk,
    # so a policy served with K actions per chunk sees its history K frames apart
    obs_stride: int = 1
    progress: bool = True

    def jsonable(self) -> dict[str, Any]:
        d = asdict(self)
        d["dataset"], d["out"] = str(self.dataset), str(self.out)
        return d


class _Stop(BaseException):
    """SIGTERM or Ctrl-C arrived: checkpoint and leave. A BaseException, like KeyboardInterrupt, so
    that no ``except Exception`` on the way (a failed evaluation is logged, not fatal) swallows it."""


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def _scalar(v: Any) -> float | None:
    try:
        f = float(v.item() if hasattr(v, "item") else v)
    except (TypeError, ValueError, RuntimeError):
        return None
    return f if math.isfinite(f) else None


def _lr_lambda(warmup: int, offset: int, total: int = 0, decay: int = 0) -> Any:
    """Factor 1 for the first ``offset`` steps (VQ-BeT's VQ-VAE phase), then linear warmup, then 1;
    with ``decay`` > 0, times a half cosine from 1 to 0 over the steps ``total - decay`` .. ``total``."""
    start = total - decay

    def f(step: int) -> float:
        if step < offset:
            return 1.0
        k = step - offset
        w = 1.0 if warmup <= 0 or k >= warmup else (k + 1) / warmup
        if decay > 0 and step >= start:
            w *= 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - start) / decay)))
        return w
    return f


def _load_dataset_meta(root: Path) -> Any:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    if not (root / "meta" / "info.json").is_file():
        raise ValueError(f"{root} is not a LeRobotDataset folder (no meta/info.json)")
    return LeRobotDatasetMetadata(f"local/{root.name}", root=root)


def _features(meta: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    from lerobot.configs.types import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    feats = dataset_to_policy_features(meta.features)
    outputs = {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}
    inputs = {k: f for k, f in feats.items() if f.type is not FeatureType.ACTION}
    if "action" not in outputs:
        raise ValueError("the dataset has no 'action' feature")
    return inputs, outputs


def _strided_deltas(delta_timestamps: dict[str, list[float]] | None,
                    stride: int) -> dict[str, list[float]] | None:
    """The observation keys' deltas (seconds) times ``stride``; action deltas unchanged. With stride K
    a policy with 2 observation steps learns from frames (t - K, t), the history the served path gives
    it when it executes K actions per chunk (one observation per chunk)."""
    if not delta_timestamps or stride == 1:
        return delta_timestamps
    return {k: [d * stride for d in v] if k.startswith("observation") else v for k, v in delta_timestamps.items()}


def _batches(dataset: Any, sampler: Any, batch_size: int, seed: int) -> Iterator[dict[str, Any]]:
    """Endless batches in the sampler's order (each ``iter(sampler)`` is one epoch, its last batch
    partial, as a DataLoader with drop_last=False): in memory for numeric datasets, else LeRobot's
    DataLoader."""
    import torch

    from safecontract.lab.train.data import FrameBatches, UnsupportedDataset

    try:
        frames = FrameBatches(dataset)
    except UnsupportedDataset:
        loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=0,
                                             drop_last=False,
                                             # its own generator: creating an iterator draws a base seed,
                                             # which from the global one would shift a resumed stream
                                             generator=torch.Generator().manual_seed(int(seed)))
        while True:
            yield from loader
    while True:
        epoch = iter(sampler)
        while chunk := list(itertools.islice(epoch, batch_size)):
            yield frames.batch(chunk)


def train(opts: TrainOptions) -> dict[str, Any]:
    """Train (or resume) and return {"step", "checkpoint", "loss", "steps_per_s", "evals"}."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.sampler import EpisodeAwareSampler, compute_sampler_state
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    torch.set_num_threads(int(opts.threads))
    with contextlib.suppress(RuntimeError):  # only settable before any inter-op work
        torch.set_num_interop_threads(int(opts.threads))
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    existing = resumable_checkpoints(out)
    if existing and not opts.resume:
        raise ValueError(f"{out} already has checkpoints (newest {existing[-1].name}); pass --resume or a new --out")
    meta = _load_dataset_meta(Path(opts.dataset))

    start_step = 0
    state: dict[str, Any] | None = None
    if opts.resume and existing:
        ckpt = existing[-1]
        state = load_training_state(ckpt)
        start_step = int(state["step"])
        trained_stride = int(state.get("options", {}).get("obs_stride", 1))
        if trained_stride != opts.obs_stride:
            raise ValueError(f"{out} was trained with --obs-stride {trained_stride}; resume with the same stride")
        import safecontract.sim_server.policies.vqbet_state  # noqa: F401  (a fresh process must know "vqbet_state")

        cfg = PreTrainedConfig.from_pretrained(str(ckpt))
        cfg.device = "cpu"
        policy = get_policy_class(cfg.type).from_pretrained(str(ckpt), config=cfg)
        preprocessor, postprocessor = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
        print(f"resuming from {ckpt} (step {start_step})", file=sys.stderr)
    else:
        inputs, outputs = _features(meta)
        torch.manual_seed(opts.seed)  # initial weights
        cfg = make_policy_config(opts.policy, inputs, outputs, tiny=opts.tiny, **opts.overrides)
        policy = get_policy_class(cfg.type)(cfg)
        preprocessor, postprocessor = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    policy.train()

    dataset = LeRobotDataset(f"local/{Path(opts.dataset).name}", root=opts.dataset,
                             delta_timestamps=_strided_deltas(resolve_delta_timestamps(cfg, meta),
                                                              opts.obs_stride))
    eps = dataset.meta.episodes
    sampler = EpisodeAwareSampler(list(eps["dataset_from_index"]), list(eps["dataset_to_index"]),
                                  drop_n_last_frames=int(getattr(cfg, "drop_n_last_frames", 0) or 0),
                                  shuffle=True, seed=int(opts.seed))
    sampler.load_state_dict(compute_sampler_state(start_step, len(sampler), opts.batch_size, 1))
    batches = _batches(dataset, sampler, opts.batch_size, opts.seed)

    opt_cfg = cfg.get_optimizer_preset()
    if opts.lr is not None:
        opt_cfg.lr = float(opts.lr)
    optimizer = opt_cfg.build(policy.get_optim_params())
    offset = int(getattr(cfg, "n_vqvae_training_steps", 0) or 0)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, _lr_lambda(opts.warmup_steps, offset, opts.steps, opts.decay_steps))
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        set_rng_state(state["rng"])
    else:
        torch.manual_seed(opts.seed + 1)  # training noise / dropout stream, independent of init
        (out / "run.json").write_text(json.dumps({"options": opts.jsonable(), "argv": sys.argv,
                                                  "policy_type": cfg.type}, indent=1))

    def checkpoint(step: int) -> Path:
        ts = {"step": step, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
              "rng": rng_state(), "options": opts.jsonable()}
        return save_checkpoint(out, step, policy, preprocessor, postprocessor, ts, keep_state=opts.keep_state)

    def evaluate(step: int, folder: Path) -> dict[str, Any]:
        from safecontract.lab.train.evaluate import evaluate_checkpoint

        saved = rng_state()  # evaluation seeds torch's global generator: keep training's stream intact
        try:
            res = evaluate_checkpoint(folder, range(opts.eval_seed, opts.eval_seed + opts.eval_episodes),
                                      task_name=opts.eval_task, exec_steps=opts.eval_exec_steps)
        except Exception as exc:  # noqa: BLE001  (a failed evaluation must not end hours of training)
            res = {"error": f"{type(exc).__name__}: {exc}"}
        finally:
            set_rng_state(saved)
        rec = {"step": step, "checkpoint": str(folder), "time": time.time(), **res}
        _append_jsonl(out / "eval.jsonl", rec)
        return rec

    stopping = False

    def on_term(signum: int, frame: Any) -> None:
        # once: a second Ctrl-C / SIGTERM (an impatient user, a supervisor repeating its signal) must
        # not interrupt the checkpoint the first one is writing
        nonlocal stopping
        if not stopping:
            stopping = True
            raise _Stop()

    old_term = signal.signal(signal.SIGTERM, on_term)
    old_int = signal.signal(signal.SIGINT, on_term)
    bar = None
    if opts.progress:
        from tqdm import tqdm

        bar = tqdm(total=opts.steps, initial=start_step, desc=f"train {cfg.type}", unit="step",
                   dynamic_ncols=True, mininterval=1.0 if sys.stderr.isatty() else 30.0)
    step = start_step
    last_loss: float | None = None
    evals: list[dict[str, Any]] = []
    window_t, window_steps, window_loss = 0.0, 0, 0.0
    rate: float | None = None
    folder: Path | None = None
    try:
        while step < opts.steps:
            t0 = time.perf_counter()
            batch = preprocessor(next(batches))
            loss, info = policy.forward(batch)
            loss.backward()
            if opt_cfg.grad_clip_norm:
                torch.nn.utils.clip_grad_norm_(policy.parameters(), opt_cfg.grad_clip_norm)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            scheduler.step()
            step += 1
            last_loss = float(loss.detach())
            window_t += time.perf_counter() - t0
            window_steps += 1
            window_loss += last_loss
            if bar is not None:
                bar.update(1)
            if step % opts.log_every == 0 or step == opts.steps:
                rate = window_steps / window_t if window_t > 0 else None
                rec = {"step": step, "loss": window_loss / window_steps, "lr": scheduler.get_last_lr()[0],
                       "steps_per_s": rate, "time": time.time()}
                rec.update({k: s for k, v in (info or {}).items() if (s := _scalar(v)) is not None})
                _append_jsonl(out / "train.jsonl", rec)
                if bar is not None:
                    bar.set_postfix(loss=f"{rec['loss']:.4f}", steps_s=f"{rate or 0:.2f}")
                window_t, window_steps, window_loss = 0.0, 0, 0.0
            due_eval = opts.eval_every > 0 and step % opts.eval_every == 0
            if step % opts.checkpoint_every == 0 or due_eval or step == opts.steps:
                folder = checkpoint(step)
                if due_eval:
                    rec = evaluate(step, folder)
                    evals.append(rec)
                    msg = (f"step {step}: evaluation failed: {rec['error']}" if "error" in rec else
                           f"step {step}: success {rec['successes']}/{rec['episodes']}, mean max coverage "
                           f"{rec['mean_max_coverage']:.3f} ({rec['wall_s']:.0f} s)")
                    if bar is not None:
                        bar.write(msg)
                    else:
                        print(msg, file=sys.stderr)
    except (KeyboardInterrupt, _Stop):
        stopping = True
        if step > start_step and (folder is None or not folder.name.endswith(f"{step:06d}")):
            print(f"\ninterrupted: writing a checkpoint at step {step} (further signals are ignored)",
                  file=sys.stderr)
            folder = checkpoint(step)
            print(f"checkpoint at step {step} -> {folder}", file=sys.stderr)
        raise KeyboardInterrupt from None
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
        if bar is not None:
            bar.close()
    return {"step": step, "checkpoint": str(folder) if folder else None, "loss": last_loss,
            "steps_per_s": rate, "evals": evals}
