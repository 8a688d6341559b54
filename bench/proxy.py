"""Proxy latency benchmark: the same openpi request stream direct to the policy server and through the proxy.

    python -m safecontract.bench.proxy [--requests 2000] [--sessions 16] [--hz 10] [--duration 10]
                                       [--load-robots 64] [--load-requests 200] [--json]

One process tree, one run:

- an echo policy server (child process, openpi protocol): answers each observation with its
  ``"chunk"`` entry, a (50, 14) float32 chunk, as ``actions`` (plus ``server_timing`` like openpi);
- the proxy (child process, ``safecontract proxy``) in front of it, with a contract calibrated from
  synthetic demonstrations (conformal scorer, so p-values + CUSUM run) and clip mode: every monitor on;
- the robot side in this process: openpi-client ``WebsocketClientPolicy``; the round trip is
  ``policy.infer(obs)`` wall time (client encode + send + server + receive + decode), the number a
  robot sees.

Part 1 (sequential): ``--requests`` requests per path after ``--warmup``, in alternating blocks
(direct, proxy, direct, ...) so that drift of the machine affects both paths alike.
Part 2 (concurrent): ``--sessions`` robots, each paced at ``--hz`` for ``--duration`` s, first
direct, then through the proxy.
Part 3 (load): ``--load-robots`` robots in a closed loop (each sends its next request as
soon as the previous answer arrived), ``--load-requests`` each, direct, through the bare relay hop
(bench/proxy_hop.py) and through the proxy:
throughput (requests/s), latency percentiles and failed robots (0 expected), and the CPU time each
process spent per request (robots, upstream, relay, proxy; psutil): on a machine where they share a
few cores, that decides throughput, and the "CPU budget" line says what the 80 % target leaves the proxy.
This is where the 64-robot load lives; the reliability suite (tests/test_reliability_*.py) keeps to
bounded checks.
Part 4 (sizes; bench/proxy_hop.py): direct, a bare websockets relay hop and the proxy,
side by side, at observations of ~3 kB, 600 kB and 2.7 MB (``--per-size`` requests each; 0 = skip).
Printed: median and p99 per path and the added latency (proxy minus direct), plus the proxy's own
in-process time per chunk from ``proxy_timing`` (total_ms - upstream_ms), and the proxy targets' "Done
when" ratios of this run (proxy/relay added per size; proxy throughput % of direct; p99 x direct).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from safecontract.proxy.enforcement.modes import mode_names

H, D = 50, 14


def _echo_server(port_queue: Any) -> None:
    """Child process: openpi-protocol echo policy server on a free loopback port."""
    import asyncio

    from websockets.asyncio.server import serve

    from safecontract.wire import msgpack_numpy as wire

    async def handler(ws: Any) -> None:
        await ws.send(wire.packb({"policy": "echo", "action_horizon": H, "action_dim": D}))
        async for message in ws:
            t0 = time.perf_counter()
            obs = wire.unpackb(message)
            response = {"actions": obs["chunk"], "server_timing": {"infer_ms": (time.perf_counter() - t0) * 1e3}}
            await ws.send(wire.packb(response))

    async def main() -> None:
        async with serve(handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
            port_queue.put(next(iter(server.sockets)).getsockname()[1])
            await asyncio.Future()

    asyncio.run(main())


def _trajectory(t: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth, stationary (T, 14) trajectory: mean-reverting velocity and position (OU-like)."""
    centre = np.linspace(-0.3, 0.3, D)  # the same task for demos and stream: in-distribution
    x = centre + rng.normal(0.0, 0.05, size=D)
    v = np.zeros(D)
    out = np.empty((t, D))
    noise = rng.normal(0.0, 0.002, size=(t, D))
    for i in range(t):
        v = 0.98 * v + noise[i] - 0.002 * (x - centre)
        x = x + v
        out[i] = x
    return out


def _demos(n: int, t: int, seed: int) -> list[np.ndarray]:
    """Demonstration episodes the contract is calibrated from."""
    rng = np.random.default_rng(seed)
    return [_trajectory(t, rng) for _ in range(n)]


def _requests(n: int, stride: int, seed: int) -> list[dict[str, np.ndarray]]:
    """n observations along ONE trajectory of the demos' process: request i carries chunk
    traj[i*stride : i*stride + 50], so consecutive chunks continue where the executed part of the
    previous one ended (what a robot streaming to a policy sees)."""
    traj = _trajectory(n * stride + H, np.random.default_rng(seed)).astype(np.float32)
    out = []
    for i in range(n):
        chunk = traj[i * stride : i * stride + H]
        out.append({"state": chunk[0].copy(), "chunk": chunk})
    return out


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"n": int(a.size), "median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


def _connect(url: str) -> Any:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # openpi-client 0.1.2 + websockets >= 15
        return WebsocketClientPolicy(url)


def sequential(direct_url: str, proxy_url: str, warm: list[dict], reqs: list[dict], block: int) -> dict[str, Any]:
    clients = {"direct": _connect(direct_url), "proxy": _connect(proxy_url)}
    for c in clients.values():
        for r in warm:
            c.infer(r)
    times: dict[str, list[float]] = {"direct": [], "proxy": []}
    overhead: list[float] = []
    guard: list[float] = []
    for b0 in range(0, len(reqs), block):
        for name in ("direct", "proxy"):
            c = clients[name]
            for r in reqs[b0 : b0 + block]:
                t0 = time.perf_counter()
                out = c.infer(r)
                times[name].append((time.perf_counter() - t0) * 1e3)
                if name == "proxy":
                    pt = out["proxy_timing"]
                    overhead.append(pt["total_ms"] - pt["upstream_ms"])
                    guard.append(pt["guard_ms"])
    for c in clients.values():
        c._ws.close()
    return {
        "direct": _stats(times["direct"]),
        "proxy": _stats(times["proxy"]),
        "proxy_internal": _stats(overhead),
        "guard_step": _stats(guard),
        "proxy_internal_without_guard": _stats([o - g for o, g in zip(overhead, guard, strict=True)]),
    }


def concurrent(url: str, reqs: list[dict], sessions: int, hz: float, duration: float) -> dict[str, Any]:
    return _stats(paced_latencies(url, reqs, sessions, hz, duration))


def paced_latencies(url: str, reqs: list[dict], sessions: int, hz: float, duration: float) -> list[float]:
    """Round-trip times (ms) of `sessions` robots, each paced at `hz` for `duration` s, phases spread."""
    period = 1.0 / hz
    results: list[list[float]] = [[] for _ in range(sessions)]
    errors: list[BaseException] = []
    clients = [_connect(url) for _ in range(sessions)]
    barrier = threading.Barrier(sessions)

    def robot(i: int) -> None:
        try:
            c = clients[i]
            c.infer(reqs[i])  # warm
            barrier.wait()
            # Spread the sessions' phases across the period, as independent robots would be.
            next_t = time.perf_counter() + period * i / sessions
            end = time.perf_counter() + duration
            k = 0
            while next_t < end:
                delay = next_t - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                r = reqs[(i * 7919 + k) % len(reqs)]  # each robot walks its own stretch of the stream
                t0 = time.perf_counter()
                c.infer(r)
                results[i].append((time.perf_counter() - t0) * 1e3)
                next_t += period
                k += 1
        except BaseException as exc:  # noqa: BLE001  (reported after join)
            errors.append(exc)

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for c in clients:
        c._ws.close()
    if errors:
        raise RuntimeError(f"{len(errors)} robot sessions failed: {errors[0]!r}")
    return [x for r in results for x in r]


def guard_alone(contract: Any, reqs: list[dict], mode: str, sessions: int, chunks: int) -> dict[str, float]:
    """The guard's own cost per chunk, in this process: ``sessions`` guards of ``contract`` fed
    round-robin (as the proxy's sessions are), median µs of ``enforce_chunk``, ``to_dict`` and
    ``observe`` (compiled kernels, warmed first). The floor under the proxy's CPU per request."""
    from safecontract.proxy import jit
    from safecontract.proxy.guard import SafetyGuard

    jit.warm_up()
    guards = [SafetyGuard(contract, mode) for _ in range(sessions)]
    times: dict[str, list[float]] = {"enforce_us": [], "to_dict_us": [], "observe_us": []}
    clock = time.perf_counter
    for k in range(chunks):
        for i, g in enumerate(guards):
            chunk = reqs[(i * 7919 + k) % len(reqs)]["chunk"]
            t0 = clock()
            _, report = g.enforce_chunk(chunk)
            t1 = clock()
            report.to_dict()
            t2 = clock()
            g.observe(report)
            t3 = clock()
            if k >= 3:  # the first chunks of a guard fill its state
                times["enforce_us"].append((t1 - t0) * 1e6)
                times["to_dict_us"].append((t2 - t1) * 1e6)
                times["observe_us"].append((t3 - t2) * 1e6)
    out = {name: float(np.median(v)) for name, v in times.items()}
    out["total_us"] = sum(out.values())
    out["sessions"] = sessions
    return out


def _cpu_seconds(pids: dict[str, int]) -> dict[str, float] | None:
    """User + system CPU seconds so far of each process (all its threads), or None without psutil."""
    try:
        import psutil
    except ImportError:
        return None
    out = {}
    for name, pid in pids.items():
        t = psutil.Process(pid).cpu_times()
        out[name] = t.user + t.system
    return out


def closed_loop(url: str, reqs: list[dict], robots: int, per_robot: int,
                cpu_pids: dict[str, int] | None = None) -> dict[str, Any]:
    """``robots`` clients, each sending ``per_robot`` requests back to back; throughput and latency.

    cpu_pids: {name: pid} of the processes whose CPU time per request (ms) is reported, measured
    over the timed part (``cpu_ms_per_request``; None when psutil is missing).
    """
    clients = [_connect(url) for _ in range(robots)]
    times: list[list[float]] = [[] for _ in range(robots)]
    errors: list[BaseException] = []
    barrier = threading.Barrier(robots + 1)

    def robot(i: int) -> None:
        try:
            c = clients[i]
            c.infer(reqs[i % len(reqs)])  # warm
            barrier.wait()
            for k in range(per_robot):
                t0 = time.perf_counter()
                c.infer(reqs[(i * 7919 + k) % len(reqs)])
                times[i].append((time.perf_counter() - t0) * 1e3)
        except BaseException as exc:  # noqa: BLE001  (counted and reported)
            errors.append(exc)
            with contextlib.suppress(threading.BrokenBarrierError):
                barrier.abort()

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(robots)]
    for t in threads:
        t.start()
    with contextlib.suppress(threading.BrokenBarrierError):
        barrier.wait()
    cpu0 = _cpu_seconds(cpu_pids or {})
    t_start = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t_start
    cpu1 = _cpu_seconds(cpu_pids or {})
    for c in clients:
        with contextlib.suppress(Exception):
            c._ws.close()
    flat = [x for r in times for x in r]
    cpu = None
    if cpu0 is not None and cpu1 is not None and flat:
        cpu = {name: (cpu1[name] - cpu0[name]) / len(flat) * 1e3 for name in cpu0}
    return {"robots": robots, "requests_per_robot": per_robot, "failed_robots": len(errors),
            "throughput_rps": len(flat) / wall if wall > 0 else 0.0, "wall_s": wall, "cpu_ms_per_request": cpu,
            **(_stats(flat) if flat else {"n": 0}),
            "first_error": repr(errors[0]) if errors else None}


def run(args: argparse.Namespace) -> dict[str, Any]:
    from safecontract.proxy.contract.calibrate import calibrate
    from safecontract.proxy.service.server import ProxyProcess

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    echo = ctx.Process(target=_echo_server, args=(q,), daemon=True)
    echo.start()
    proxy = None
    relay = None
    try:
        echo_port = q.get(timeout=30)
        if args.per_size > 0 or args.load_robots > 0:  # the floor of a Python proxy, for both parts
            from safecontract.bench.proxy_hop import relay_server

            relay = ctx.Process(target=relay_server, args=(f"ws://127.0.0.1:{echo_port}", q), daemon=True)
            relay.start()
            relay_port = q.get(timeout=30)
        demos = _demos(40, 400, seed=args.seed)
        contract, _report = calibrate(demos, alpha=0.05, seed=args.seed, name="bench")
        tmp = Path(tempfile.mkdtemp(prefix="safecontract-bench-"))
        contract.to_json(tmp / "bench.json")
        proxy = ProxyProcess.spawn(
            [
                "--upstream", f"ws://127.0.0.1:{echo_port}",
                "--contract", str(tmp / "bench.json"),
                "--mode", args.mode,
                *(["--exec-steps", str(args.exec_steps)] if args.exec_steps else []),
                "--db", str(tmp / "bench.db"),
                "--log-level", "warning",
            ],
            log_path=str(tmp / "proxy.log"),
        )
        direct_url, proxy_url = f"ws://127.0.0.1:{echo_port}", proxy.ws_url
        reqs = _requests(args.warmup + args.requests, args.exec_steps or H, seed=args.seed + 1)
        seq = sequential(direct_url, proxy_url, reqs[: args.warmup], reqs[args.warmup :], args.block)
        conc_direct = concurrent(direct_url, reqs, args.sessions, args.hz, args.duration)
        conc_proxy = concurrent(proxy_url, reqs, args.sessions, args.hz, args.duration)
        by_size = None
        if args.per_size > 0:
            from safecontract.bench.proxy_hop import by_size as measure_sizes

            urls = {"direct": direct_url, "relay": f"ws://127.0.0.1:{relay_port}", "proxy": proxy_url}
            by_size = measure_sizes(urls, reqs, _connect, per_size=min(args.per_size, len(reqs) - 20))
        load = None
        if args.load_robots > 0:
            guard = guard_alone(contract, reqs, args.mode, args.load_robots, 60)
            pids = {"robots": os.getpid(), "upstream": echo.pid, "relay": relay.pid, "proxy": proxy.proc.pid}
            n, k = args.load_robots, args.load_requests
            load = {"direct": closed_loop(direct_url, reqs, n, k, pids),
                    "relay": closed_loop(f"ws://127.0.0.1:{relay_port}", reqs, n, k, pids),
                    "proxy": closed_loop(proxy_url, reqs, n, k, pids), "guard_alone": guard}
        return {
            "chunk": [H, D],
            "contract": {"conformal": contract.soft is not None and contract.soft.scorer is not None, "mode": args.mode,
                         "exec_steps": args.exec_steps, "n_demo_episodes": len(demos)},
            "sequential": {**seq, "added_median_ms": seq["proxy"]["median_ms"] - seq["direct"]["median_ms"],
                           "added_p99_ms": seq["proxy"]["p99_ms"] - seq["direct"]["p99_ms"]},
            "concurrent": {
                "sessions": args.sessions, "hz": args.hz, "duration_s": args.duration,
                "direct": conc_direct, "proxy": conc_proxy,
                "added_median_ms": conc_proxy["median_ms"] - conc_direct["median_ms"],
                "added_p99_ms": conc_proxy["p99_ms"] - conc_direct["p99_ms"],
            },
            "load": load,
            "by_size": by_size,
            "cpus": os.cpu_count(),
            # Other work on the machine inflates every tail number: record how busy it was.
            "loadavg_after": list(os.getloadavg()),
        }
    finally:
        if proxy is not None:
            proxy.terminate()
        if relay is not None:
            relay.terminate()
            relay.join(5)
        echo.terminate()
        echo.join(5)


def _print(res: dict[str, Any]) -> None:
    def row(name: str, s: dict[str, float]) -> str:
        return (f"  {name:<24} n={s['n']:>6}  median {s['median_ms']:7.3f} ms  p99 {s['p99_ms']:7.3f} ms  "
                f"max {s['max_ms']:8.2f} ms")

    s, c = res["sequential"], res["concurrent"]
    c0 = res["contract"]
    print(f"SafeContract proxy benchmark: (50, 14) float32 chunks, calibrated contract, mode {c0['mode']}, "
          f"exec_steps {c0['exec_steps'] or 'all'}, all monitors; {res['cpus']} CPUs, "
          f"load average {res['loadavg_after'][0]:.2f} at the end")
    print("sequential (one robot, back to back):")
    print(row("direct", s["direct"]))
    print(row("through proxy", s["proxy"]))
    print(row("proxy in-process time", s["proxy_internal"]))
    print(row("  of which guard.step", s["guard_step"]))
    print(row("  of which the rest", s["proxy_internal_without_guard"]))
    print(f"  added latency: median {s['added_median_ms']:+.3f} ms (target <= 0.5), "
          f"p99 {s['added_p99_ms']:+.3f} ms (target <= 2)")
    print(f"concurrent ({c['sessions']} robots at {c['hz']:g} Hz for {c['duration_s']:g} s each path):")
    print(row("direct", c["direct"]))
    print(row("through proxy", c["proxy"]))
    print(f"  added latency: median {c['added_median_ms']:+.3f} ms, p99 {c['added_p99_ms']:+.3f} ms")
    load = res.get("load")
    if load:
        d, p = load["direct"], load["proxy"]
        print(f"load ({p['robots']} robots, closed loop, {p['requests_per_robot']} requests each):")
        for name, x in (("direct", d), ("bare relay hop", load["relay"]), ("through proxy", p)):
            if x["n"]:
                print(row(name, x) + f"  {x['throughput_rps']:8.0f} req/s  failed robots {x['failed_robots']}")
            else:
                print(f"  {name:<24} every robot failed: {x['first_error']}")
        if d["n"] and p["n"]:
            print(f"  proxy throughput {100 * p['throughput_rps'] / d['throughput_rps']:.0f} % of direct, "
                  f"p99 {p['p99_ms'] / d['p99_ms']:.2f} x direct")
        _print_cpu(load, res["cpus"])
    if res.get("by_size"):
        from safecontract.bench.proxy_hop import print_rows

        print_rows(res["by_size"])
    from safecontract.bench.proxy_hop import print_done_when

    print_done_when(res)


def cpu_budget_ms(load: dict[str, Any], cpus: int, share: float = 0.8) -> float | None:
    """CPU ms per request the proxy may spend for ``share`` of direct throughput on ``cpus`` cores
    shared with the robots and the upstream: cpus / (share x direct req/s), less what the robots and
    the upstream spent per request in the direct run. None without CPU figures."""
    d = load["direct"]
    cpu = d.get("cpu_ms_per_request")
    if not cpu or not d["throughput_rps"]:
        return None
    return cpus * 1e3 / (share * d["throughput_rps"]) - cpu["robots"] - cpu["upstream"]


def _print_cpu(load: dict[str, Any], cpus: int) -> None:
    if not all(load[k].get("cpu_ms_per_request") for k in ("direct", "relay", "proxy")):
        return
    print("  CPU time per request (ms, all threads of each process; cores busy = CPU s / wall s):")
    for name in ("direct", "relay", "proxy"):
        x = load[name]
        cpu = x["cpu_ms_per_request"]
        shown = {"robots": cpu["robots"], "upstream": cpu["upstream"]}
        if name != "direct":
            shown[name] = cpu[name]
        cores = sum(shown.values()) * 1e-3 * x["throughput_rps"]
        print(f"    {name:<7} " + "  ".join(f"{k} {v:6.3f}" for k, v in shown.items())
              + f"   cores busy {cores:4.2f} of {cpus}")
    g = load.get("guard_alone")
    if g:
        print(f"  the guard alone, in this process ({g['sessions']} guards round-robin, medians): enforce "
              f"{g['enforce_us']:.1f} + report {g['to_dict_us']:.1f} + observe {g['observe_us']:.1f} "
              f"= {g['total_us'] / 1e3:.3f} ms per chunk")
    budget = cpu_budget_ms(load, cpus)
    if budget is not None:
        floor = load["relay"]["cpu_ms_per_request"]["relay"] + (g["total_us"] / 1e3 if g else 0.0)
        print(f"  CPU budget: 80 % of direct leaves the proxy {budget:.3f} ms per request on {cpus} cores; "
              f"the bare relay hop spends {load['relay']['cpu_ms_per_request']['relay']:.3f}, relay + guard alone "
              f"{floor:.3f}, the proxy {load['proxy']['cpu_ms_per_request']['proxy']:.3f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m safecontract.bench.proxy", description=__doc__.split("\n")[0])
    p.add_argument("--requests", type=int, default=2000, help="measured requests per path (sequential part)")
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--block", type=int, default=250, help="alternation block size")
    p.add_argument("--sessions", type=int, default=16)
    p.add_argument("--hz", type=float, default=10.0)
    p.add_argument("--duration", type=float, default=10.0, help="seconds per path (concurrent part)")
    p.add_argument("--load-robots", type=int, default=64, help="closed-loop robots of the load part (0 = skip it)")
    p.add_argument("--load-requests", type=int, default=200, help="requests per robot in the load part")
    p.add_argument("--per-size", type=int, default=300,
                   help="requests per path and observation size, direct / relay hop / proxy (0 = skip)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mode", choices=mode_names(), default="clip")
    p.add_argument("--exec-steps", type=int, default=None, help="proxy --exec-steps (default: all 50)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    args = p.parse_args(argv)
    res = run(args)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        _print(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
