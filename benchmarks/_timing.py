"""Timing shared by the benchmark scripts: medians of calls interleaved round-robin, so that a drift of the machine
(another job, the clock, the memory) hits every compared function alike."""

from __future__ import annotations

import time
from typing import Callable

import numpy as np


def median_interleaved(fns: dict[str, Callable[[], object]], *, repeats: int, warmup: int = 1) -> dict[str, float]:
    """Median seconds per call of each function: ``warmup`` calls each first, then ``repeats`` round-robin rounds."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}
