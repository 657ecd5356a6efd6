"""Timing helpers of the bench: repeated timings, their percentiles, and the same call after an idle gap."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def timings(fn: Callable[[], object], repeat: int, warmup: int = 3) -> np.ndarray:
    """Return wall-clock durations (s) of ``repeat`` calls of fn after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeat)
    clock = time.perf_counter
    for i in range(repeat):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def summary(t: np.ndarray, scale: float = 1e6, unit: str = "us") -> dict:
    """Return {p50, p90, p99, p99.9, max, mean, n, unit} of durations t scaled to the unit."""
    s = np.asarray(t) * scale
    return {"p50": float(np.percentile(s, 50)), "p90": float(np.percentile(s, 90)),
            "p99": float(np.percentile(s, 99)), "p99.9": float(np.percentile(s, 99.9)), "max": float(s.max()),
            "mean": float(s.mean()),
            "n": int(s.size), "unit": unit}


def after_idle(fn: Callable[[], object], n: int, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Return the durations (s) of fn() back to back and after ``gap`` s of sleep each, n of each."""
    fn()
    hot = timings(fn, n)
    cold = np.empty(n)
    for i in range(n):
        time.sleep(gap)
        t = time.perf_counter()
        fn()
        cold[i] = time.perf_counter() - t
    return hot, cold

