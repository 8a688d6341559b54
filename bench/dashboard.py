"""Dashboard overhead benchmark: proxy round trip with the Rerun sink off and on, in the same run.

    python -m safecontract.bench dashboard [--requests 2000] [--sessions 8] [--hz 10] [--duration 10]
                                           [--outputs web save] [--exec-steps K] [--isolation process|thread]
                                           [--camera] [--json]

One process tree, one run:

- the echo policy server of ``bench.proxy`` (child process; answers each observation's (50, 14)
  float32 ``"chunk"`` as ``actions``);
- two proxies (child processes, in-process ``ProxyServer`` each, same calibrated contract, clip mode,
  every monitor and the conformal detector on): **off** without a sink, **on** with a ``RerunSink``
  on its EventBus (default outputs: ``web`` (gRPC server + web viewer process, no browser attached)
  and ``save`` (a .rrd file)), so the sink's worker thread competes for the proxy's GIL and the
  machine's cores exactly as in production;
- the robot side in this process: openpi-client ``WebsocketClientPolicy.infer`` wall time.

Part 1 (sequential, back to back: the highest chunk rate, where the sink must drop): ``--requests``
per proxy in alternating blocks (off, on, off, ...), so machine drift hits both alike.
Part 2 (paced): ``--sessions`` robots at ``--hz`` each for ``--duration`` s per proxy, in
``--rounds`` alternating off/on rounds.
``--camera``: every observation also carries a 160x160 RGB frame, as the demo's robots send (the proxy
forwards it verbatim and its camera hook puts 2 Hz of them on the sink's events, undecoded).
Printed: median and p99 per proxy and the relative difference (target: within 5 %), plus the
sink's counters (events logged, dropped).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.proxy.enforcement.modes import mode_names

H, D = 50, 14  # ALOHA-sized chunks (openpi's usual horizon)


# The same echo upstream, demonstrations and request stream as the proxy benchmark, so the two
# benchmarks measure the same workload.
from safecontract.bench.proxy import _connect, _demos, _echo_server, _requests, _stats  # noqa: E402
from safecontract.bench.proxy import paced_latencies as _paced  # noqa: E402


def _proxy_child(upstream: str, contract_path: str, db: str, mode: str, exec_steps: int | None,
                 outputs: list[str], isolation: str, port_q: Any, stop_evt: Any, stats_q: Any) -> None:
    """Child process: one proxy (in-process ProxyServer), optionally with a RerunSink on its bus."""
    import logging

    logging.basicConfig(level=logging.WARNING)
    from safecontract.proxy.contract.model import Contract
    from safecontract.proxy.service.config import ProxyConfig
    from safecontract.proxy.service.server import ProxyServer

    cfg = ProxyConfig(upstream=upstream, port=0, contract=contract_path, mode=mode, exec_steps=exec_steps,
                      db_path=db, log_level="warning")
    srv = ProxyServer(cfg).start()
    sink = None
    if outputs:
        from safecontract.dashboard.sink import RerunSink

        sink = RerunSink(srv.service.bus, outputs, app_id="safecontract-bench", contract=Contract.load(contract_path),
                         isolation=isolation).start()
    port_q.put((srv.port, sink.web_url if sink else None))
    stop_evt.wait()
    stats: dict[str, Any] = {}
    if sink is not None:
        t0 = time.perf_counter()
        sink.close()
        stats = {**sink.stats(), "close_s": time.perf_counter() - t0}
    srv.stop()
    stats_q.put((bool(outputs), stats))


def _alternating(urls: dict[str, str], reqs: list[dict], warmup: int, block: int) -> dict[str, Any]:
    clients = {name: _connect(url) for name, url in urls.items()}
    for c in clients.values():
        for r in reqs[:warmup]:
            c.infer(r)
    times: dict[str, list[float]] = {name: [] for name in urls}
    measured = reqs[warmup:]
    for b0 in range(0, len(measured), block):
        for name, c in clients.items():
            for r in measured[b0 : b0 + block]:
                t0 = time.perf_counter()
                c.infer(r)
                times[name].append((time.perf_counter() - t0) * 1e3)
    for c in clients.values():
        c._ws.close()
    return {name: _stats(t) for name, t in times.items()}


def _rel(on: dict[str, float], off: dict[str, float], key: str) -> float:
    return (on[key] - off[key]) / off[key] * 100.0


def run(args: argparse.Namespace) -> dict[str, Any]:
    from safecontract.proxy.contract.calibrate import calibrate

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    echo = ctx.Process(target=_echo_server, args=(q,), daemon=True)
    echo.start()
    procs: dict[str, Any] = {}
    stop_evt = ctx.Event()
    stats_q = ctx.Queue()
    tmp = Path(tempfile.mkdtemp(prefix="safecontract-bench-dashboard-"))
    outputs = [("save " + str(tmp / "bench.rrd")) if o == "save" else o for o in args.outputs]
    try:
        echo_port = q.get(timeout=30)
        demos = _demos(40, 400, seed=args.seed)
        contract, _ = calibrate(demos, alpha=0.05, seed=args.seed, name="bench")
        contract.to_json(tmp / "bench.json")
        urls: dict[str, str] = {}
        web_url = None
        for name, outs in (("off", []), ("on", outputs)):
            port_q = ctx.Queue()
            # Not daemonic: the sink's own child process must be allowed (stopped via stop_evt / finally).
            p = ctx.Process(target=_proxy_child, daemon=False, args=(
                f"ws://127.0.0.1:{echo_port}", str(tmp / "bench.json"), str(tmp / f"{name}.db"), args.mode,
                args.exec_steps, outs, args.isolation, port_q, stop_evt, stats_q))
            p.start()
            procs[name] = p
            port, url = port_q.get(timeout=60)
            urls[name] = f"ws://127.0.0.1:{port}"
            web_url = web_url or url
        reqs = _requests(args.requests + args.warmup, args.exec_steps or H, seed=args.seed + 1)
        if args.camera:
            # What `safecontract sim --camera` robots send: a rendered frame with every observation;
            # the proxy's camera hook hands (2 Hz of) them to the sink undecoded.
            frame = np.random.default_rng(args.seed).integers(0, 256, (160, 160, 3), dtype=np.uint8)
            reqs = [{**r, "observation.image": frame} for r in reqs]
        seq = _alternating(urls, reqs, args.warmup, args.block)
        # Alternating rounds (off, on, off, on, ...) so load from the rest of the machine hits both alike.
        paced_ms: dict[str, list[float]] = {"off": [], "on": []}
        for _ in range(args.rounds):
            for name in ("off", "on"):
                paced_ms[name] += _paced(urls[name], reqs, args.sessions, args.hz, args.duration / args.rounds)
        paced = {name: _stats(ms) for name, ms in paced_ms.items()}
        stop_evt.set()
        sink_stats = {}
        for _ in procs:
            has_sink, stats = stats_q.get(timeout=60)
            sink_stats = stats if has_sink else sink_stats
        for p in procs.values():
            p.join(30)
        rrd = tmp / "bench.rrd"
        return {
            "chunk": [H, D], "mode": args.mode, "exec_steps": args.exec_steps, "outputs": args.outputs,
            "isolation": args.isolation,
            "sequential": {**seq, "median_diff_pct": _rel(seq["on"], seq["off"], "median_ms"),
                           "p99_diff_pct": _rel(seq["on"], seq["off"], "p99_ms")},
            "paced": {"sessions": args.sessions, "hz": args.hz, "duration_s": args.duration, **paced,
                      "median_diff_pct": _rel(paced["on"], paced["off"], "median_ms"),
                      "p99_diff_pct": _rel(paced["on"], paced["off"], "p99_ms")},
            "sink": sink_stats,
            "rrd_bytes": rrd.stat().st_size if rrd.exists() else None,
            "web_url": web_url,
            "cpus": os.cpu_count(),
        }
    finally:
        stop_evt.set()
        for p in procs.values():
            p.join(15)
            if p.is_alive():
                p.terminate()
                p.join(5)
        echo.terminate()
        echo.join(5)


def _print(res: dict[str, Any]) -> None:
    def row(name: str, s: dict[str, float]) -> str:
        return (f"  {name:<12} n={s['n']:>6}  median {s['median_ms']:7.3f} ms  p99 {s['p99_ms']:7.3f} ms  "
                f"max {s['max_ms']:8.2f} ms")

    s, p, k = res["sequential"], res["paced"], res["sink"]
    print(f"SafeContract dashboard benchmark: (50, 14) float32 chunks, mode {res['mode']}, exec_steps "
          f"{res['exec_steps'] or 'all'}, sink outputs {' + '.join(res['outputs'])}, isolation {res['isolation']}; "
          f"{res['cpus']} CPUs, load average {os.getloadavg()[0]:.1f}")
    print("sequential (one robot, back to back, alternating blocks):")
    print(row("sink off", s["off"]))
    print(row("sink on", s["on"]))
    print(f"  difference: median {s['median_diff_pct']:+.1f} %, p99 {s['p99_diff_pct']:+.1f} % (target: within 5 %)")
    print(f"paced ({p['sessions']} robots at {p['hz']:g} Hz for {p['duration_s']:g} s each):")
    print(row("sink off", p["off"]))
    print(row("sink on", p["on"]))
    print(f"  difference: median {p['median_diff_pct']:+.1f} %, p99 {p['p99_diff_pct']:+.1f} % (target: within 5 %)")
    print(f"sink: events taken {k.get('taken')}, logged {k.get('events_logged')}, dropped {k.get('dropped')}, "
          f"batches {k.get('batches')}, errors {k.get('errors')}, close {k.get('close_s', float('nan')):.2f} s; "
          f".rrd {res['rrd_bytes']} bytes")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m safecontract.bench dashboard", description=__doc__.split("\n")[0])
    p.add_argument("--requests", type=int, default=2000, help="measured requests per proxy (sequential part)")
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--block", type=int, default=250, help="alternation block size")
    p.add_argument("--sessions", type=int, default=8)
    p.add_argument("--hz", type=float, default=10.0)
    p.add_argument("--duration", type=float, default=10.0, help="seconds per proxy (paced part)")
    p.add_argument("--rounds", type=int, default=4, help="alternating off/on rounds the paced duration is split into")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mode", choices=mode_names(), default="clip")
    p.add_argument("--exec-steps", type=int, default=None, help="proxy --exec-steps (default: all 50)")
    p.add_argument("--outputs", nargs="+", choices=["web", "save"], default=["web", "save"],
                   help="sink outputs when on")
    p.add_argument("--isolation", choices=["process", "thread"], default="process", help="RerunSink isolation")
    p.add_argument("--camera", action="store_true",
                   help="every observation also carries a 160x160 RGB camera frame (the demo's robots)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    args = p.parse_args(argv)
    res = run(args)
    print(json.dumps(res, indent=2) if args.json else "", end="\n" if args.json else "")
    if not args.json:
        _print(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
