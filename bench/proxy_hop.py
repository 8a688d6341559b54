"""The floor of a Python proxy, and round trips by observation size, for bench/proxy.py.

- ``relay_server``: a child process that is a *bare* ``websockets`` asyncio relay hop: per robot
  connection it opens one upstream connection and forwards every frame verbatim both ways (metadata
  included), with no decode, guard or events. What the proxy adds beyond this is the proxy's own cost.
- ``print_done_when``: the proxy targets from one run of bench/proxy.py (per-size ratios, load).
- ``by_size``: sequential round trips of openpi-client robots, direct / bare relay / proxy, in
  alternating blocks, with observations of ~1 kB (state + the chunk the echo server returns), and
  with a uint8 camera image added to reach ~600 kB and ~2.7 MB.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

# (label, image shape or None): the state and the (50, 14) float32 chunk the echo server returns
# are 2.8 kB; 448x448x3 uint8 is 602 kB; 960x960x3 uint8 is 2.76 MB.
SIZES: tuple[tuple[str, tuple[int, ...] | None], ...] = (
    ("~3 kB", None), ("600 kB", (448, 448, 3)), ("2.7 MB", (960, 960, 3)))


def relay_server(upstream_url: str, port_queue: Any) -> None:
    """Child process: the bare relay hop on a free loopback port, in front of ``upstream_url``."""
    import asyncio

    from websockets.asyncio.client import connect
    from websockets.asyncio.server import serve

    async def handler(robot: Any) -> None:
        async with connect(upstream_url, compression=None, max_size=None, ping_interval=None) as upstream:
            await robot.send(await upstream.recv())  # metadata
            async for message in robot:
                await upstream.send(message)
                await robot.send(await upstream.recv())

    async def main() -> None:
        async with serve(handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
            port_queue.put(next(iter(server.sockets)).getsockname()[1])
            await asyncio.Future()

    asyncio.run(main())


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"n": int(a.size), "median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99))}


def by_size(urls: dict[str, str], reqs: list[dict[str, np.ndarray]], connect: Callable[[str], Any], *,
            per_size: int, block: int = 50, warmup: int = 20) -> list[dict[str, Any]]:
    """Per size: median / p99 round trip (ms) per path, and what the relay and the proxy add to direct.

    urls: {"direct": ..., "relay": ..., "proxy": ...}. reqs: at least ``warmup + per_size`` requests.
    """
    out = []
    rng = np.random.default_rng(0)
    for label, shape in SIZES:
        image = None if shape is None else rng.integers(0, 255, size=shape, dtype=np.uint8)
        series = [r if image is None else {**r, "image": image} for r in reqs[: warmup + per_size]]
        clients = {name: connect(url) for name, url in urls.items()}
        for c in clients.values():
            for r in series[:warmup]:
                c.infer(r)
        times: dict[str, list[float]] = {name: [] for name in urls}
        measured = series[warmup:]
        for b0 in range(0, len(measured), block):
            for name, c in clients.items():
                for r in measured[b0 : b0 + block]:
                    t0 = time.perf_counter()
                    c.infer(r)
                    times[name].append((time.perf_counter() - t0) * 1e3)
        for c in clients.values():
            c._ws.close()
        stats = {name: _stats(ms) for name, ms in times.items()}
        direct = stats["direct"]["median_ms"]
        row = {"size": label, "bytes": len(_packed(series[0])), **stats,
               "relay_added_median_ms": stats["relay"]["median_ms"] - direct,
               "proxy_added_median_ms": stats["proxy"]["median_ms"] - direct}
        row["proxy_over_relay"] = row["proxy_added_median_ms"] / max(row["relay_added_median_ms"], 1e-6)
        out.append(row)
    return out


def _packed(obs: dict[str, np.ndarray]) -> bytes:
    from openpi_client import msgpack_numpy

    return msgpack_numpy.packb(obs)


def print_rows(rows: list[dict[str, Any]]) -> None:
    print("By observation size (sequential, medians; direct / bare websockets relay hop / proxy):")
    for r in rows:
        print(f"  {r['size']:>7} ({r['bytes'] / 1e3:8.1f} kB)  direct {r['direct']['median_ms']:7.3f}  "
              f"relay {r['relay']['median_ms']:7.3f} (+{r['relay_added_median_ms']:.3f})  "
              f"proxy {r['proxy']['median_ms']:7.3f} (+{r['proxy_added_median_ms']:.3f})  "
              f"proxy/relay added {r['proxy_over_relay']:.1f}x   [ms]")


def print_done_when(res: dict[str, Any]) -> None:
    """The proxy targets, from this run: proxy/relay added <= 1.5x per size; >= 80 % of direct
    throughput and p99 <= 2x direct under the closed-loop load."""
    parts = []
    if res.get("by_size"):
        ratios = ", ".join(f"{r['size'].strip()} {r['proxy_over_relay']:.1f}x" for r in res["by_size"])
        ok = all(r["proxy_over_relay"] <= 1.5 for r in res["by_size"])
        parts.append(f"  proxy/relay added (target <= 1.5x each): {ratios}  [{'met' if ok else 'NOT met'}]")
    load = res.get("load")
    if load and load["direct"]["n"] and load["proxy"]["n"]:
        d, r, p = load["direct"], load["relay"], load["proxy"]
        share, p99x = p["throughput_rps"] / d["throughput_rps"], p["p99_ms"] / d["p99_ms"]
        relay = f"; relay {100 * r['throughput_rps'] / d['throughput_rps']:.0f} %" if r["n"] else ""
        parts.append(f"  {p['robots']} robots: proxy {100 * share:.0f} % of direct throughput (target >= 80 %"
                     f"{relay}) [{'met' if share >= 0.8 else 'NOT met'}], p99 {p99x:.2f}x direct (target <= 2x) "
                     f"[{'met' if p99x <= 2 else 'NOT met'}]")
    if parts:
        print("Proxy targets, this run:")
        print("\n".join(parts))

