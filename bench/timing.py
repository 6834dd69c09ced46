"""What the benchmark scripts share: the best of repeated timings, and the machine a figure was measured on."""

from __future__ import annotations

import json
import os
import pathlib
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


def write_result(result: dict, path: pathlib.Path | None) -> None:
    """Write a benchmark's ``result`` as JSON to ``path`` (its folder made if needed) and say so; no path, nothing."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {path}")


def node_waits(pid: int) -> int | None:
    """How often the threads of process ``pid`` that are not Fast DDS's (its threads are named ``dds.*``) have
    blocked so far: their voluntary context switches (``/proc/<pid>/task``, Linux). For a node, about its executor's
    waits for work, and those of a thread of its own (the bridge's receive loop, the virtual MABX's server). A thread
    that ends while they are read is left out; None once the process has exited."""
    try:
        tasks = list(pathlib.Path(f"/proc/{pid}/task").iterdir())
    except (FileNotFoundError, ProcessLookupError):
        return None
    waits = 0
    for task in tasks:
        try:
            if (task / "comm").read_text().startswith("dds."):
                continue
            status = (task / "status").read_text()
        except (FileNotFoundError, ProcessLookupError):
            continue
        waits += next(int(line.split()[1]) for line in status.splitlines()
                      if line.startswith("voluntary_ctxt_switches"))
    return waits


def cpu_seconds(pid: int) -> float | None:
    """The CPU time process ``pid`` has used so far, user and system, in seconds (``/proc/<pid>/stat``, Linux), or
    None once it has exited."""
    try:
        stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = stat[stat.rindex(")") + 2:].split()   # after the command name, which may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")   # utime, stime: fields 14 and 15
