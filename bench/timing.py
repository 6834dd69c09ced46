"""What the benchmark scripts share: the best of repeated timings, and the machine a figure was measured on."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable

import numpy as np


def best_seconds(run: Callable[[], object], repeats: int) -> float:
    """The shortest wall time of ``repeats`` calls of ``run`` (the one least disturbed by other load)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return min(times)


def machine() -> dict:
    """The machine and software a figure was measured with, for the JSON next to it."""
    return {"python": platform.python_version(), "numpy": np.__version__,
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0]}
