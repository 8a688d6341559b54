"""Timing helpers for benchmarks: medians and percentiles of repeated calls (noisy 2-core box)."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def time_calls(fn: Callable[[], object], *, repeat: int, warmup: int = 20) -> np.ndarray:
    """Per-call wall times in seconds for `repeat` calls of fn, after `warmup` calls."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeat)
    for i in range(repeat):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out


def fmt_us(seconds: float) -> str:
    us = seconds * 1e6
    if us < 1000:
        return f"{us:,.1f} µs"
    if us < 1e6:
        return f"{us / 1000:,.2f} ms"
    return f"{us / 1e6:,.2f} s"


def print_table(title: str, header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    print(f"\n{title}")
    print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))
