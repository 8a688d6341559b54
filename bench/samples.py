"""Sample dispersion's cost: what ``--samples N`` adds per chunk, against a real policy server.

    python -m safecontract.bench.samples [--checkpoint data/checkpoints/pusht/vqbet_state-014000]
        [--samples 1 4 8] [--episodes 3] [--max-steps 100] [--samples-wait 1.0] [--exec-steps K] [--json]

One stack (``lab/stack.py``): ``safecontract policy-server --policy CHECKPOINT`` (one process, one torch thread,
a policy instance per connection) and one ``safecontract proxy --mode monitor --samples N --samples-wait S`` per N,
all on loopback. The robot is openpi-client's ``WebsocketClientPolicy`` in this process, driving PushT: per
episode (seed = 0, 1, ...; the same seeds for every N, the N interleaved episode by episode so the machine's
drift touches each alike) one connection, one request per chunk, K executed steps (default: the served horizon).

Per N, over every chunk after each episode's warm-up (up to and including its first chunk with all N samples
received: until then the extra connections are opening and the policy server loads the checkpoint for each;
their count is the "warm-up chunks" column): the robot's round trip (``infer`` wall time), the proxy's
``upstream_ms`` (its own exchange) and ``safety.samples.extra_wait_ms`` (how long the answer waited for the extra
samples after the robot's own one), the extra inferences and received samples per chunk, and the median per-chunk
dispersion. "added vs N=1" is the median round trip minus N = 1's. ``--samples-wait`` defaults to 1 s so every
sample is waited for: the full cost (with the proxy's default 0.05 s the robot waits at most that, and late
samples are missing instead). On a machine of few cores the extra inferences also slow the robot's own one
(``upstream ms`` grows with N): that is part of the cost.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
import warnings
from typing import Any

import numpy as np

DEFAULT_CHECKPOINT = "data/checkpoints/pusht/vqbet_state-014000"


def _episode(url: str, seed: int, max_steps: int, exec_steps: int | None) -> list[dict[str, Any]]:
    """One PushT episode through ``url``: per chunk {rt_ms, upstream_ms, added_ms, samples}."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from safecontract.clients.tasks import make_task

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="connect\\(\\) must be used", category=DeprecationWarning)
        client = WebsocketClientPolicy(url)
    task = make_task("pusht")
    rows = []
    try:
        meta = client.get_server_metadata()
        k = int(exec_steps or meta["action_horizon"])
        obs = {**task.reset(seed), "reset": True, "seed": seed}
        t, done = 0, False
        while not done and t < max_steps:
            t0 = time.perf_counter()
            out = client.infer(obs)
            rt = (time.perf_counter() - t0) * 1e3
            timing = out["proxy_timing"]
            rows.append({"rt_ms": rt, "upstream_ms": timing["upstream_ms"], "added_ms": timing["added_ms"],
                         "samples": out["safety"].get("samples")})
            for a in np.asarray(out["actions"], dtype=np.float64)[:k]:
                obs, done, _info = task.step(a)
                t += 1
                if done or t >= max_steps:
                    break
    finally:
        task.close()
        client._ws.close()
    return rows


def _median(xs: list[float]) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.median(xs)) if xs else math.nan


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m safecontract.bench.samples", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
    p.add_argument("--samples", type=int, nargs="+", default=[1, 4, 8])
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--samples-wait", type=float, default=1.0)
    p.add_argument("--exec-steps", type=int, default=None)
    p.add_argument("--json", action="store_true", help="print the table as JSON too")
    args = p.parse_args(argv)

    from safecontract.bench._timing import print_table
    from safecontract.lab.stack import LocalStack, ProxySpec, absolute_local_spec

    extra = ("--samples-wait", str(args.samples_wait), "--upstream-timeout", "10")
    proxies = {f"n{n}": ProxySpec(mode="monitor", exec_steps=args.exec_steps, upstream_timeout=10.0,
                                  extra_args=("--samples", str(n), *extra)) for n in args.samples}
    load0 = os.getloadavg()
    chunks: dict[int, list[dict[str, Any]]] = {n: [] for n in args.samples}
    warmup: dict[int, list[int]] = {n: [] for n in args.samples}
    with tempfile.TemporaryDirectory(prefix="bench-samples-") as tmp, \
            LocalStack(tmp, policies=[absolute_local_spec(args.checkpoint)], proxies=proxies) as stack:
        for ep in range(args.episodes):
            for n in args.samples:
                rows = _episode(stack.robot_url(proxy=f"n{n}"), ep, args.max_steps, args.exec_steps)
                # Warm-up: until the first chunk with every sample received, the extra connections are still
                # opening (the policy server loads the checkpoint per connection); counted apart.
                full = next((i for i, r in enumerate(rows) if r["samples"] is None or r["samples"]["received"] == n),
                            len(rows))
                warmup[n].append(full + 1)
                chunks[n].extend(rows[full + 1:])
    load1 = os.getloadavg()

    table, rows_out = [], []
    base = None
    for n in args.samples:
        cs = chunks[n]
        costs = [c["samples"] for c in cs if c["samples"]]
        rt = _median([c["rt_ms"] for c in cs])
        base = rt if base is None and n == 1 else base
        row = {
            "n": n, "chunks": len(cs), "warmup_chunks_median": float(np.median(warmup[n])),
            "extra_inferences_per_chunk": float(np.mean([c["extra_inferences"] for c in costs])) if costs else 0.0,
            "received_per_chunk": float(np.mean([c["received"] for c in costs])) if costs else 1.0,
            "rt_ms_median": rt,
            "upstream_ms_median": _median([c["upstream_ms"] for c in cs]),
            "extra_wait_ms_median": _median([c["extra_wait_ms"] for c in costs]) if costs else 0.0,
            "extra_wait_ms_p95": float(np.percentile([c["extra_wait_ms"] for c in costs], 95)) if costs else 0.0,
            "proxy_added_ms_median": _median([c["added_ms"] for c in cs]),
            "added_vs_n1_ms": rt - base if base is not None else math.nan,
            "entropy_median": _median([c["sample_dispersion_entropy"] for c in costs]) if costs else math.nan,
            "mmd_median": _median([c["sample_dispersion_mmd"] for c in costs]) if costs else math.nan,
        }
        rows_out.append(row)
        table.append([str(n), str(row["chunks"]), f"{row['warmup_chunks_median']:g}",
                      f"{row['extra_inferences_per_chunk']:.2f}",
                      f"{row['received_per_chunk']:.2f}", f"{row['rt_ms_median']:.2f}",
                      f"{row['upstream_ms_median']:.2f}", f"{row['extra_wait_ms_median']:.2f}",
                      f"{row['extra_wait_ms_p95']:.2f}", f"{row['proxy_added_ms_median']:.2f}",
                      f"{row['added_vs_n1_ms']:+.2f}", f"{row['entropy_median']:.3f}", f"{row['mmd_median']:.3f}"])
    print_table(f"sample dispersion cost: {args.checkpoint}, {args.episodes} PushT episodes x {args.max_steps} "
                f"steps per N, --samples-wait {args.samples_wait:g} s (medians over the chunks after each episode's "
                f"warm-up; load average {load0[0]:.1f} -> {load1[0]:.1f})",
                ["N", "chunks", "warm-up chunks", "extra inf/chunk", "received/chunk", "round trip ms", "upstream ms",
                 "extra wait ms", "extra wait p95", "proxy added ms", "added vs N=1 ms", "entropy", "mmd²"], table)
    if args.json:
        print(json.dumps({"checkpoint": args.checkpoint, "samples_wait": args.samples_wait,
                          "loadavg": [load0[0], load1[0]], "rows": rows_out}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
