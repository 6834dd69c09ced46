"""The soak: the full graph in real time for an hour, and what it costs over time.

The graph as ``h2df rig run --plant mabx --clock realtime`` makes it (the virtual MABX and the bridge over UDP, the
PPO and TD3 agents, the selector, the reference, the recorder; h2df_bringup.rig) runs ``--minutes`` of engine
cycles at 0.08 s each (60: 45,000 cycles, with a generated reference of that length). Measured:

- memory: the resident set (``VmRSS`` of ``/proc/<pid>/status``) of every node's process, sampled every
  ``--sample-s``; its growth per node from the first sample after ``--warmup-s`` (start-up allocation left out) to
  the last, and per hour (the slope of a least-squares line through those samples); ``rss.png`` plots them all;
- held cycles: engine cycles after the loop closed that the virtual MABX ran on its base calibration because no
  command came in time (``STATUS_FALLBACK_APPLIED`` in the bag), with the counters that say why (the selector's
  late candidates and dropped decisions, the MABX's commands too late, the bridge's late reports);
- latency in the first and the last window of ``--window-min`` (10, or a third of a shorter run): the loop latency
  (engine cycle received by the selector to the Actuation published, ``SelectorStatus.loop_latency_us``), the
  selector's own turnaround and each agent's (engine cycle received to candidate published), median, p99, p99.9
  and max, by the decisions' and candidates' stamps;
- every cycle in the bag: the engine cycles recorded, contiguous from 0.

Goals: RSS growth under 10 MB per node over the hour, no held cycle, the loop latency's p99 in the last window
within 20 % of the first window's.

    python bench/bench_soak.py [--minutes 60] [--sample-s 10] [--warmup-s 60] [--window-min 10] [--out RUN_DIR]
        [--json OUT.json]

The run directory (default: a new folder under /tmp) keeps the bag, the logs, ``rss.png`` and ``soak.json`` (or
``--json``).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import tempfile
import threading
import time
from dataclasses import asdict, dataclass

import matplotlib
import numpy as np
from h2df_agent.selector_node import DIAGNOSTIC_NAME as SELECTOR
from h2df_bringup.rig.plan import RigConfig, plan_graph
from h2df_bringup.rig.run import RigRun
from h2df_mabx_bridge.bridge_node import DIAGNOSTIC_NAME as BRIDGE
from h2df_mabx_bridge.virtual_mabx import DIAGNOSTIC_NAME as VIRTUAL_MABX
from h2df_common.bag import read_messages
from h2df_common.msgtypes import message_class
from h2df_common.dds import loopback_environment
from h2df_common.diagnostics import values_of
from h2df_common.signals import CYCLE_TIME_S
from h2df_common.stamps import ns_from_stamp
from h2df_common.topics import (CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, MESSAGE_TYPES,
                               SELECTOR_STATUS_TOPIC)
from h2df_training.report import read_run, run_metrics

from timing import machine, write_result

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)

GOALS = {"rss_growth_mb": 10.0, "held_cycles": 0, "loop_latency_p99_change": 0.2}
"""RSS growth per node over the run, held cycles, and the loop latency's p99 in the last window against the first
(a fraction: 0.2 is within 20 %)."""
EngineCycle = message_class(MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])


@dataclass(frozen=True)
class SoakConfig:
    """How long the soak runs and how it samples."""

    minutes: float = 60.0
    """Minutes of engine cycles at real time (0.08 s each)."""
    sample_s: float = 10.0
    """Time between two memory samples."""
    warmup_s: float = 60.0
    """Samples before this (from the first) are left out of the growth: the nodes' start-up allocation."""
    window_min: float = 10.0
    """The first and the last window whose latencies are compared, minutes (a third of a shorter run)."""

    @property
    def cycles(self) -> int:
        """The engine cycles of ``minutes``."""
        return round(self.minutes * 60.0 / CYCLE_TIME_S)


def rss_mb(pid: int) -> float | None:
    """The resident set of process ``pid`` in MB (``VmRSS``), or None once it has exited (a zombie, exited and not
    yet reaped, has a status without ``VmRSS``)."""
    try:
        status = pathlib.Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    kilobytes = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")), None)
    return None if kilobytes is None else kilobytes / 1024.0


class RssSampler:
    """Samples every node's resident set every ``period_s`` in a thread of its own, from start to stop."""

    def __init__(self, run: RigRun, period_s: float) -> None:
        self.run = run
        self.period_s = period_s
        self.times_s: list[float] = []
        """Seconds from the first sample."""
        self.rss_mb: dict[str, list[float]] = {name: [] for name in run.nodes}
        """Node -> its RSS at each sample (NaN once it has exited)."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample_until_stopped, name="rss_sampler", daemon=True)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc_info) -> None:
        self._stop.set()
        self._thread.join()

    def _sample_until_stopped(self) -> None:
        start = time.monotonic()
        while True:
            self.times_s.append(time.monotonic() - start)
            for name, series in self.rss_mb.items():
                rss = rss_mb(self.run.nodes[name].process.pid)
                series.append(np.nan if rss is None else rss)
            if self._stop.wait(self.period_s):
                return


def memory_figures(times_s: list[float], rss: list[float], warmup_s: float) -> dict:
    """First, last and largest RSS [MB]; the growth from the first sample after ``warmup_s`` to the last, and per
    hour (the least-squares slope through the samples after ``warmup_s``)."""
    t, y = np.array(times_s), np.array(rss)
    steady = (t >= warmup_s) & np.isfinite(y)
    slope = float(np.polyfit(t[steady], y[steady], 1)[0]) if np.count_nonzero(steady) >= 2 else float("nan")
    last = float(y[np.isfinite(y)][-1])
    after_warmup = float(y[steady][0]) if steady.any() else None
    return {"first_mb": round(float(y[0]), 2), "after_warmup_mb": None if after_warmup is None else
            round(after_warmup, 2), "last_mb": round(last, 2), "max_mb": round(float(np.nanmax(y)), 2),
            "growth_mb": None if after_warmup is None else round(last - after_warmup, 2),
            "growth_mb_per_h": round(slope * 3600.0, 2)}


def percentiles(values) -> dict | None:
    """Median, p99, p99.9 and max of ``values`` [us] (None when there are none)."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return None
    return {"median": round(float(np.median(values)), 1), "p99": round(float(np.percentile(values, 99)), 1),
            "p99.9": round(float(np.percentile(values, 99.9)), 1), "max": round(float(values.max()), 1)}


def latency_windows(bag: pathlib.Path, window_s: float) -> dict:
    """The loop latency, the selector's turnaround and each agent's, in the first and the last ``window_s`` of the
    decisions' (and candidates') stamps: name -> ``{"first": ..., "last": ...}`` of :func:`percentiles`."""
    series: dict[str, list[tuple[int, float]]] = {"loop_latency": [], "selector_turnaround": []}
    for _, _, status in read_messages(bag, [SELECTOR_STATUS_TOPIC]):
        stamp = ns_from_stamp(status.header.stamp)
        series["loop_latency"].append((stamp, status.loop_latency_us))
        series["selector_turnaround"].append((stamp, status.turnaround_us))
    for _, _, candidate in read_messages(bag, [CANDIDATE_TOPIC]):
        stamp = ns_from_stamp(candidate.header.stamp)
        series.setdefault(f"agent_{candidate.agent}_turnaround", []).append(
            (stamp, (stamp - ns_from_stamp(candidate.received_stamp)) / 1e3))
    stamps = [t for t, _ in series["loop_latency"]]
    first_until, last_from = min(stamps) + window_s * 1e9, max(stamps) - window_s * 1e9
    return {name: {"first": percentiles([v for t, v in values if t < first_until]),
                   "last": percentiles([v for t, v in values if t > last_from])}
            for name, values in series.items()}


def held_cycles(bag: pathlib.Path) -> list[int]:
    """Engine cycles after the first that ran a command in which the MABX applied its base calibration."""
    flags = {m.cycle: m.status_flags for _, _, m in read_messages(bag, [ENGINE_CYCLE_TOPIC])}
    closed = min((k for k, f in flags.items() if f & EngineCycle.STATUS_RL_ACTIVE), default=max(flags))
    return sorted(k for k, f in flags.items() if k > closed and f & EngineCycle.STATUS_FALLBACK_APPLIED)


def last_diagnostics(bag: pathlib.Path) -> dict[str, dict[str, str]]:
    """Status name -> the values of its last status on /diagnostics in the bag."""
    last: dict[str, dict[str, str]] = {}
    for _, _, array in read_messages(bag, [DIAGNOSTICS_TOPIC]):
        if array.status:
            last[array.status[0].name] = values_of(array)
    return last


def counter(values: dict[str, str], key: str) -> int:
    """Counter ``key`` of a status's values (0 when absent: the selector lists a counter once it counted one)."""
    return int(values.get(key, 0))


def plot_rss(path: pathlib.Path, sampler: RssSampler, memory: dict[str, dict]) -> None:
    """``rss.png``: every node's RSS over the run, its growth per hour in the legend."""
    figure, ax = plt.subplots(figsize=(10, 5))
    minutes = np.array(sampler.times_s) / 60.0
    for name, series in sampler.rss_mb.items():
        ax.plot(minutes, series, lw=1.2, label=f"{name}: {memory[name]['growth_mb_per_h']:+.1f} MB/h")
    ax.set_xlabel("time [min]")
    ax.set_ylabel("RSS [MB]")
    ax.set_title("resident set of each node (growth: slope after the warm-up)")
    ax.legend(fontsize=8, loc="center right")
    ax.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def soak(config: SoakConfig, run_dir: pathlib.Path) -> dict:
    """Run the soak into ``run_dir`` and measure it (see the module docstring)."""
    cycles = config.cycles
    rig = RigConfig(plant="mabx", clock="realtime", cycles=cycles, overrides=(f"reference.n_cycles={cycles}",))
    print(f"soak: {cycles} cycles at real time ({config.minutes:g} min) -> {run_dir}")
    with RigRun(plan_graph(rig, run_dir)) as run:
        with RssSampler(run, config.sample_s) as sampler:
            run.wait()
    memory = {name: memory_figures(sampler.times_s, series, config.warmup_s)
              for name, series in sampler.rss_mb.items()}
    plot_rss(run_dir / "rss.png", sampler, memory)

    bag = run_dir / "bag"
    metrics = run_metrics(read_run(bag))
    diagnostics = last_diagnostics(bag)
    selector, vmabx, bridge = (diagnostics.get(name, {}) for name in (SELECTOR, VIRTUAL_MABX, BRIDGE))
    held = held_cycles(bag)
    why = {"virtual_mabx_commands_too_late": counter(vmabx, "commands_too_late"),
           "late_candidates": {agent: counter(selector, f"late_candidates_{agent}") for agent in rig.agents},
           "selector_decisions_at_deadline": counter(selector, "decisions_at_deadline"),
           "selector_dropped_decisions": counter(selector, "dropped_decisions"),
           "bridge_late_reports": counter(bridge, "late"), "bridge_missed_reports": counter(bridge, "gaps")}
    window_s = min(config.window_min * 60.0, config.minutes * 60.0 / 3)
    latency = latency_windows(bag, window_s)
    first, last = (latency["loop_latency"][edge]["p99"] for edge in ("first", "last"))
    every_cycle = metrics["engine_cycles"] == cycles and metrics["missing_cycles"] == 0
    growth = {name: m["growth_mb"] for name, m in memory.items()}
    return {
        "config": {**asdict(config), "cycles": cycles}, "goals": GOALS, "machine": machine(), "run_dir": str(run_dir),
        "seconds": round(run.seconds, 1), "engine_cycles": metrics["engine_cycles"],
        "missing_cycles": metrics["missing_cycles"], "every_cycle_in_the_bag": every_cycle,
        "memory": memory, "rss_growth_mb": growth, "held_cycles": len(held), "held_cycle_list": held[:50],
        "why_held": why, "latency_window_s": round(window_s, 1), "latency_us": latency,
        "loop_latency_p99_change": round(last / first - 1.0, 3),
        "sources": {name: figures["share"] for name, figures in metrics["sources"].items()},
        "cycles_above_any_hard_limit": metrics["cycles_above_any_hard_limit"],
        "goals_met": {
            "rss_growth_mb": all(g is not None and g < GOALS["rss_growth_mb"] for g in growth.values()),
            "held_cycles": len(held) == GOALS["held_cycles"],
            "loop_latency_p99_change": last <= first * (1.0 + GOALS["loop_latency_p99_change"]),
            "every_cycle_in_the_bag": every_cycle},
        "rss_samples": {"times_s": [round(t, 1) for t in sampler.times_s],
                        "rss_mb": {name: [round(v, 2) for v in series] for name, series in sampler.rss_mb.items()}},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    defaults = SoakConfig()
    parser.add_argument("--minutes", type=float, default=defaults.minutes,
                        help="minutes of engine cycles at real time (default %(default)s)")
    parser.add_argument("--sample-s", type=float, default=defaults.sample_s, help="seconds between memory samples")
    parser.add_argument("--warmup-s", type=float, default=defaults.warmup_s,
                        help="seconds of samples left out of the growth (start-up allocation)")
    parser.add_argument("--window-min", type=float, default=defaults.window_min,
                        help="minutes of the first and the last latency window (at most a third of the run)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="run directory to create (must not exist)")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json",
                        help="write the figures here (default: RUN_DIR/soak.json)")
    args = parser.parse_args()
    config = SoakConfig(args.minutes, args.sample_s, args.warmup_s, args.window_min)
    if config.cycles < 30 or not (config.sample_s > 0 and config.warmup_s >= 0 and config.window_min > 0):
        parser.error("give --minutes of at least 0.04, --sample-s and --window-min above 0, --warmup-s at least 0")
    os.environ.update(loopback_environment())
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    run_dir = args.out or pathlib.Path(tempfile.mkdtemp(prefix="bench_soak_")) / "run"

    result = soak(config, run_dir)
    summary = {key: result[key] for key in ("seconds", "engine_cycles", "missing_cycles", "rss_growth_mb",
                                            "held_cycles", "why_held", "loop_latency_p99_change", "goals_met")}
    summary["loop_latency_p99_us"] = {edge: result["latency_us"]["loop_latency"][edge]["p99"]
                                      for edge in ("first", "last")}
    print(json.dumps(summary, indent=2))
    write_result(result, args.json or run_dir / "soak.json")


if __name__ == "__main__":
    main()
