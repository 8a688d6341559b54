"""`safecontract train --dataset DIR --policy {diffusion,act,vqbet} --out DIR`: CPU training, resumable."""

from __future__ import annotations

import argparse
import json
import sys

_DESCRIPTION = """\
Train a LeRobot policy (Diffusion Policy, ACT, or a state-only VQ-BeT) on a local LeRobotDataset
(e.g. from 'safecontract record-demos --format lerobot'), with configurations sized for a CPU,
seeded, on ONE torch thread by default. Never touches the Hugging Face Hub.

Output (OUT):
  checkpoints/<step>/   a save_pretrained folder that 'safecontract policy-server --policy FOLDER'
                        serves as is, plus training_state.pt (optimizer, scheduler, step, RNG
                        states) in the newest --keep-state checkpoints
  final                 symlink to the newest checkpoint
  train.jsonl           loss, lr, steps/s every --log-every steps
  eval.jsonl            every --eval-every steps: seeded episodes through the project's own path
                        (LeRobotPolicy + the task client): success rate, mean max coverage
  run.json              the options and command line of the run

--resume continues from the newest checkpoint with a training state, with the same data order
and random streams (bit-for-bit the parameters an uninterrupted run reaches); without one it
starts fresh. Ctrl-C / SIGTERM write a checkpoint first; a hard kill loses at most one
--checkpoint-every interval. Configurations: docs/design/learned_policies.md.
"""

_EPILOG = """\
examples:
  safecontract record-demos --task pusht --episodes 200 --seed 1000 --format lerobot --out data/pusht
  OMP_NUM_THREADS=1 safecontract train --dataset data/pusht --policy diffusion --out runs/diffusion \\
      --steps 30000 --checkpoint-every 1000 --eval-every 2000 --eval-episodes 20
  safecontract train --dataset data/pusht --policy diffusion --out runs/diffusion --steps 40000 --resume
  safecontract policy-server --policy runs/diffusion/final
"""


def _override(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    if isinstance(parsed, list):
        parsed = tuple(parsed)
    return key, parsed


def register(sub: argparse._SubParsersAction) -> None:
    from safecontract.lab.train.configs import POLICY_KINDS

    p = sub.add_parser("train", help="train ACT / Diffusion / VQ-BeT on a local LeRobotDataset (CPU, resumable)",
                       description=_DESCRIPTION, epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, metavar="DIR", help="LeRobotDataset folder (meta/info.json inside)")
    p.add_argument("--policy", required=True, choices=POLICY_KINDS, help="architecture")
    p.add_argument("--out", required=True, metavar="DIR", help="run folder (checkpoints, logs)")
    p.add_argument("--steps", type=int, default=100_000,
                   help="total optimizer steps to reach (default 100000; with --resume: the new total)")
    p.add_argument("--seed", type=int, default=0, help="seed of weights, data order and noise (default 0)")
    p.add_argument("--batch-size", type=int, default=64, help="batch size (default 64)")
    p.add_argument("--lr", type=float, default=None, help="learning rate (default: the config's, 1e-4)")
    p.add_argument("--warmup-steps", type=int, default=500, help="linear LR warmup (default 500)")
    p.add_argument("--decay-steps", type=int, default=0, metavar="K",
                   help="decay the LR to 0 along a half cosine over the last K steps before --steps (default 0: "
                        "constant after the warmup). With --resume it applies from the resumed step on, e.g. "
                        "to anneal a run trained at a constant LR")
    p.add_argument("--checkpoint-every", type=int, default=1000, metavar="K", help="checkpoint interval (default 1000)")
    p.add_argument("--eval-every", type=int, default=2000, metavar="K",
                   help="evaluate every K steps (default 2000; 0: never). Evaluates the checkpoint saved then")
    p.add_argument("--eval-episodes", type=int, default=20, metavar="E", help="episodes per evaluation (default 20)")
    p.add_argument("--eval-seed", type=int, default=0, help="first evaluation seed (default 0: seeds 0..E-1)")
    p.add_argument("--eval-task", default="pusht", help="task evaluated on (default pusht)")
    p.add_argument("--eval-exec-steps", type=int, default=None, metavar="K",
                   help="actions executed per chunk in evaluation (default: the served chunk)")
    p.add_argument("--log-every", type=int, default=50, help="train.jsonl interval in steps (default 50)")
    p.add_argument("--keep-state", type=int, default=2,
                   help="newest checkpoints that keep their optimizer state (default 2; older stay servable)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: see the design note)")
    p.add_argument("--set", dest="overrides", type=_override, action="append", default=[], metavar="KEY=VALUE",
                   help="override a policy config field (JSON value), e.g. --set n_action_steps=8")
    p.add_argument("--obs-stride", type=int, default=1, metavar="K",
                   help="space the observation history K frames apart in training (default 1: consecutive "
                        "frames). The proxy path sends one observation per executed chunk, so a policy "
                        "served with K actions per chunk (Diffusion here: 4) sees its history K frames "
                        "apart; train with the same K to match. Fixed for a run (checked on --resume)")
    p.add_argument("--tiny", action="store_true", help="test-sized models (seconds per step)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os
    from pathlib import Path

    # before torch is imported: OpenMP's pool follows it (torch.set_num_threads is set in train too)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))

    from safecontract.lab.train.loop import TrainOptions, train

    opts = TrainOptions(dataset=Path(args.dataset), policy=args.policy, out=Path(args.out), steps=args.steps,
                        seed=args.seed, batch_size=args.batch_size, lr=args.lr, warmup_steps=args.warmup_steps,
                        decay_steps=args.decay_steps,
                        checkpoint_every=args.checkpoint_every, eval_every=args.eval_every,
                        eval_episodes=args.eval_episodes, eval_seed=args.eval_seed, eval_task=args.eval_task,
                        eval_exec_steps=args.eval_exec_steps, log_every=args.log_every,
                        keep_state=args.keep_state, resume=args.resume, threads=args.threads, tiny=args.tiny,
                        overrides=dict(args.overrides), progress=not args.no_progress,
                        obs_stride=args.obs_stride)
    for name in ("steps", "batch_size", "checkpoint_every", "eval_episodes", "log_every", "threads", "obs_stride"):
        if getattr(opts, name) < 1:
            print(f"error: --{name.replace('_', '-')} must be >= 1", file=sys.stderr)
            return 2
    if not 0 <= opts.decay_steps <= opts.steps:
        print("error: --decay-steps must be between 0 and --steps", file=sys.stderr)
        return 2
    try:
        result = train(opts)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"step {result['step']}: loss {result['loss']}, checkpoint {result['checkpoint']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m safecontract.commands.train ...``: the same command without loading the other CLI
    commands (a long background run then depends only on the training path)."""
    parser = argparse.ArgumentParser(prog="safecontract")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
