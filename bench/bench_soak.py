"""The soak run: the full graph for an hour at real time, and what it costs over time.

The graph as ``h2df rig run --plant mabx --clock realtime`` makes it (the
virtual MABX and the bridge over UDP, the PPO and TD3 agents, the selector, the
reference, the recorder; h2df_bringup.rig) runs ``--cycles`` engine cycles,
45,000 by default: one hour at 0.08 s a cycle, with a generated reference of
that length. Measured:

- memory: the resident set (``VmRSS`` of ``/proc/<pid>/status``) of every node's
  process, sampled every ``--sample-s``; the growth per hour is the slope of a
  least-squares line through the samples after ``--warmup-s`` (start-up
  allocation left out), and ``rss.png`` in the run directory plots them all;
- deadline misses: engine cycles the virtual MABX ran on its base calibration
  because no command came in time (from the bag, after the first cycle), the
  selector's late candidates, decisions at the deadline and dropped decisions,
  the virtual MABX's commands too late and the bridge's late reports (their
  last counters on ``/diagnostics`` in the bag);
- turnaround: agent (engine cycle received to candidate published) and
  selector (``SelectorStatus.turnaround_us``) median, p99, p99.9 and max, from
  the stamps in the bag (h2df_training.report.read_run);
- every cycle in the bag: the engine cycles recorded, contiguous from 0.

Goals: memory growth under 10 MB per process per hour, no missed deadline,
turnaround p99.9 at most 5 ms. A run shorter than the hour extrapolates the
growth from its slope.

    python bench/bench_soak.py [--cycles 45000] [--sample-s 10] [--warmup-s 60] [--out RUN_DIR] [--json OUT.json]

The run directory (default: a new folder under /tmp) keeps the bag, the logs,
``rss.png`` and ``soak.json`` (or ``--json``).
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
from h2df_bringup.rig.plan import RigConfig, plan_graph
from h2df_bringup.rig.run import RigRun
from h2df_mabx_bridge.bridge_node import DIAGNOSTIC_NAME as BRIDGE
from h2df_mabx_bridge.virtual_mabx import DIAGNOSTIC_NAME as VIRTUAL_MABX
from h2df_plant.bag import read_messages
from h2df_plant.diagnostics import values_of
from h2df_plant.signals import CYCLE_TIME_S
from h2df_plant.topics import DIAGNOSTICS_TOPIC
from h2df_training.report import read_run, run_metrics

from timing import machine, write_result

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)

GOALS = {"rss_growth_mb_per_h": 10.0, "deadline_misses": 0, "turnaround_p99_9_us": 5000.0}
SELECTOR = "h2df_agent: selector"
"""The selector's name on /diagnostics."""


@dataclass(frozen=True)
class SoakConfig:
    """How long the soak runs and how it samples."""

    cycles: int = 45_000
    """Engine cycles at real time (0.08 s each): 45,000 is one hour."""
    sample_s: float = 10.0
    """Time between two memory samples."""
    warmup_s: float = 60.0
    """Samples before this (from the first) are left out of the growth: the nodes' start-up allocation."""


def rss_mb(pid: int) -> float | None:
    """The resident set of process ``pid`` in MB (``VmRSS``), or None once it has exited."""
    try:
        status = pathlib.Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    kilobytes = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:"))
    return kilobytes / 1024.0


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
    """First, last and largest RSS [MB] and the growth per hour (least-squares slope after ``warmup_s``)."""
    t, y = np.array(times_s), np.array(rss)
    steady = (t >= warmup_s) & np.isfinite(y)
    slope = float(np.polyfit(t[steady], y[steady], 1)[0]) if np.count_nonzero(steady) >= 2 else float("nan")
    return {"first_mb": round(float(y[0]), 2), "after_warmup_mb": round(float(y[steady][0]), 2) if steady.any()
            else None, "last_mb": round(float(y[np.isfinite(y)][-1]), 2), "max_mb": round(float(np.nanmax(y)), 2),
            "growth_mb_per_h": round(slope * 3600.0, 2)}


def percentiles(values: np.ndarray) -> dict | None:
    """Median, p99, p99.9 and max of ``values`` [us] (None when there are none)."""
    if values.size == 0:
        return None
    return {"median": round(float(np.median(values)), 1), "p99": round(float(np.percentile(values, 99)), 1),
            "p99.9": round(float(np.percentile(values, 99.9)), 1), "max": round(float(values.max()), 1)}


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
    rig = RigConfig(plant="mabx", clock="realtime", cycles=config.cycles,
                    overrides=(f"reference.n_cycles={config.cycles}",))
    print(f"soak: {config.cycles} cycles at real time ({config.cycles * CYCLE_TIME_S / 60:.0f} min) -> {run_dir}")
    with RigRun(plan_graph(rig, run_dir)) as run:
        with RssSampler(run, config.sample_s) as sampler:
            run.wait()
    memory = {name: memory_figures(sampler.times_s, series, config.warmup_s)
              for name, series in sampler.rss_mb.items()}
    plot_rss(run_dir / "rss.png", sampler, memory)

    bag = run_dir / "bag"
    record = read_run(bag)
    metrics = run_metrics(record)
    diagnostics = last_diagnostics(bag)
    selector, vmabx, bridge = (diagnostics.get(name, {}) for name in (SELECTOR, VIRTUAL_MABX, BRIDGE))
    misses = {"plant_fallback_cycles": metrics["plant_fallback_cycles"],
              "virtual_mabx_commands_too_late": counter(vmabx, "commands_too_late"),
              "late_candidates": {agent: counter(selector, f"late_candidates_{agent}") for agent in rig.agents},
              "selector_decisions_at_deadline": counter(selector, "decisions_at_deadline"),
              "selector_dropped_decisions": counter(selector, "dropped_decisions"),
              "bridge_late_reports": counter(bridge, "late"), "bridge_missed_reports": counter(bridge, "gaps")}
    turnaround = {f"agent {agent}": percentiles(values) for agent, values in record.agent_turnaround_us.items()}
    turnaround["selector"] = percentiles(record.selector_turnaround_us)
    missed = (misses["plant_fallback_cycles"] + misses["virtual_mabx_commands_too_late"]
              + sum(misses["late_candidates"].values()) + misses["selector_dropped_decisions"])
    every_cycle = metrics["engine_cycles"] == config.cycles and metrics["missing_cycles"] == 0
    return {
        "config": asdict(config), "goals": GOALS, "machine": machine(), "run_dir": str(run_dir),
        "seconds": round(run.seconds, 1), "engine_cycles": metrics["engine_cycles"],
        "missing_cycles": metrics["missing_cycles"], "every_cycle_in_the_bag": every_cycle,
        "memory": memory, "deadline_misses": misses, "turnaround_us": turnaround,
        "sources": {name: figures["share"] for name, figures in metrics["sources"].items()},
        "cycles_above_any_hard_limit": metrics["cycles_above_any_hard_limit"],
        "goals_met": {
            "rss_growth_mb_per_h": all(m["growth_mb_per_h"] < GOALS["rss_growth_mb_per_h"] for m in memory.values()),
            "deadline_misses": missed == GOALS["deadline_misses"],
            "turnaround_p99_9_us": all(t is not None and t["p99.9"] <= GOALS["turnaround_p99_9_us"]
                                       for t in turnaround.values()),
            "every_cycle_in_the_bag": every_cycle},
        "rss_samples": {"times_s": [round(t, 1) for t in sampler.times_s],
                        "rss_mb": {name: [round(v, 2) for v in series] for name, series in sampler.rss_mb.items()}},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    defaults = SoakConfig()
    parser.add_argument("--cycles", type=int, default=defaults.cycles,
                        help="engine cycles at real time (default %(default)s: one hour; 3000: 4 minutes)")
    parser.add_argument("--sample-s", type=float, default=defaults.sample_s, help="seconds between memory samples")
    parser.add_argument("--warmup-s", type=float, default=defaults.warmup_s,
                        help="seconds of samples left out of the growth (start-up allocation)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="run directory to create (must not exist)")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json",
                        help="write the figures here (default: RUN_DIR/soak.json)")
    args = parser.parse_args()
    if args.cycles < 2 or not (args.sample_s > 0 and args.warmup_s >= 0):
        parser.error("give --cycles of at least 2, --sample-s above 0 and --warmup-s of at least 0")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    run_dir = args.out or pathlib.Path(tempfile.mkdtemp(prefix="bench_soak_")) / "run"

    result = soak(SoakConfig(args.cycles, args.sample_s, args.warmup_s), run_dir)
    summary = {key: result[key] for key in ("seconds", "engine_cycles", "missing_cycles", "memory",
                                            "deadline_misses", "turnaround_us", "goals_met")}
    print(json.dumps(summary, indent=2))
    write_result(result, args.json or run_dir / "soak.json")


if __name__ == "__main__":
    main()
