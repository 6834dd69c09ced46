"""The node graph's goals: lockstep cycles per second, and agent and selector turnaround in real time.

Every figure comes from a graph run as ``h2df rig run`` makes it (recorder,
PPO and TD3 agents, selector, reference, source; h2df_bringup.rig), reported
by ``h2df report`` (h2df_training.report) from the stamps in its bag:

(a) Lockstep: cycles per second of the whole closed loop, with the GRU plant
    node and with the bridge and the virtual MABX over UDP (the cycles over the
    time from the first engine cycle to the last), that every cycle is in the bag,
    and where the CPU goes: each node's CPU time (user and system, /proc) per
    cycle, from a tenth of the run to the latest of its five to nine tenths at
    which every node still ran its cycles (:func:`graph_run`), and how often its
    threads (not DDS's) blocked per cycle (its executor's waits for work: each is
    one wake-up). Both cores are busy in lockstep, so the rate is about the
    inverse of the CPU a cycle takes, summed over nodes.
(b) Real time (``--clock realtime``, GRU plant, one cycle every 0.08 s): agent
    turnaround (engine cycle received to candidate published), the selector's
    turnaround (its last awaited input received to actuation published) and the
    loop latency (engine cycle received by the selector to actuation published),
    median, p99, p99.9 and max. Goal: agent and selector turnaround each at most
    0.5 ms at p99 (the paper: 1 ms on a Raspberry Pi 400).

    python bench/bench_graph.py [--quick] [--realtime-only] [--json OUT.json]

``--quick`` runs 300 lockstep and 100 real-time cycles instead of 3,000 and 500;
``--realtime-only`` skips the lockstep runs. Each run notes the load average
(1 minute) of the computer when it started: the figures depend on what else runs.
The runs stay in ``--runs DIR`` (default: a new folder under /tmp).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import tempfile
import time
from dataclasses import asdict, dataclass

from h2df_bringup.rig.plan import RigConfig, plan_graph
from h2df_bringup.rig.record import LOG_DIR
from h2df_bringup.rig.run import RigRun
from h2df_common.bag import read_messages
from h2df_common.stamps import ns_from_stamp
from h2df_common.topics import BAG_DIR, ENGINE_CYCLE_TOPIC
from h2df_training.report import report_run

from timing import cpu_seconds, machine, node_waits, write_result

GOALS = {"agent_turnaround_p99_us": 500.0, "selector_turnaround_p99_us": 500.0}


@dataclass(frozen=True)
class BenchConfig:
    """What to measure."""

    lockstep_cycles: int = 3000
    """Cycles of each lockstep run."""
    realtime_cycles: int = 500
    """Cycles of the real-time run (0.08 s each)."""


QUICK = BenchConfig(lockstep_cycles=300, realtime_cycles=100)
"""``--quick``'s sizes."""


def graph_run(config: RigConfig, run_dir: pathlib.Path) -> tuple[RigRun, dict, dict[str, dict[str, float]]]:
    """Run the graph of ``config`` into ``run_dir`` and report it: the finished run, its metrics, and per node its
    CPU time [ms] (``cpu_ms``) and its threads' waits (``waits``, :func:`timing.node_waits`) per engine cycle.

    The usage is read at a tenth of the run (past the start-up) and at five to
    nine tenths; it is counted from the first reading to the last later one
    taken while every node still ran and before the last engine cycle (a runner
    that sees a tenth late may find the source gone, or the graph past its
    cycles), per engine cycle published in between (the stamps in the bag: the
    runner's count of cycles seen lags the graph by as much as its process
    waits for a core). ``RuntimeError`` if no reading after the first was.
    """
    with RigRun(plan_graph(config, run_dir)) as run:
        readings = []
        for tenth in (1, 5, 6, 7, 8, 9):
            run.wait(until_cycle=config.cycles * tenth // 10)
            readings.append((_usage_by_node(run), time.time_ns()))
        run.wait()
    cycles_in_bag = read_messages(run_dir / BAG_DIR, [ENGINE_CYCLE_TOPIC])
    stamps = [ns_from_stamp(cycle.header.stamp) for _, _, cycle in cycles_in_bag]
    (start, start_ns), *later = readings
    last_cycle_ns = max(stamps)
    ends = [(usage, ns) for usage, ns in later if usage.keys() == start.keys() and ns <= last_cycle_ns]
    if not ends:
        raise RuntimeError(f"the runner read the nodes' CPU time too late ({len(stamps)} engine cycles in the bag, "
                           f"the last before its readings, or a node gone by half the run): this computer was too "
                           f"busy; run again with less beside it (see the logs in {run_dir / LOG_DIR})")
    end, end_ns = ends[-1]
    cycles = sum(start_ns <= stamp <= end_ns for stamp in stamps)
    usage = {"cpu_ms": {name: round(1e3 * (end[name][0] - start[name][0]) / cycles, 3) for name in start},
             "waits": {name: round((end[name][1] - start[name][1]) / cycles, 2) for name in start}}
    return run, report_run(run_dir), usage


def _usage_by_node(run: RigRun) -> dict[str, tuple[float, int]]:
    """Node -> the CPU seconds its process used so far and its threads' waits, for the nodes that ran all the while
    they were read (one that exited meanwhile is left out)."""
    used = {}
    for name in run.nodes:
        process = run.process(name)
        cpu_s, waits = cpu_seconds(process.pid), node_waits(process.pid)
        if cpu_s is not None and waits is not None and process.poll() is None:
            used[name] = (cpu_s, waits)
    return used


def lockstep(plant: str, cycles: int, runs: pathlib.Path) -> dict:
    """Cycles per second of a lockstep run on ``plant`` (gru or mabx), and each node's CPU and waits per cycle."""
    load = os.getloadavg()[0]
    run, metrics, usage = graph_run(RigConfig(plant=plant, clock="lockstep", cycles=cycles),
                                    runs / f"lockstep_{plant}")
    cpu_ms, waits = usage["cpu_ms"], usage["waits"]
    return {"load_average_1min": load, "cycles": metrics["engine_cycles"], "missing_cycles": metrics["missing_cycles"],
            "every_cycle_recorded": metrics["engine_cycles"] == cycles and metrics["first_cycle"] == 0,
            "seconds": round(run.seconds, 3), "cycles_per_s": round((metrics["engine_cycles"] - 1) / run.seconds, 1),
            "cpu_ms_per_cycle": cpu_ms, "cpu_ms_per_cycle_total": round(sum(cpu_ms.values()), 3),
            "waits_per_cycle": waits, "cpu_us_per_wait": {name: round(1e3 * cpu_ms[name] / waits[name], 1)
                                                          for name in cpu_ms if waits[name] > 0},
            "imep_rmse_bar": metrics["imep_rmse_bar"], "run_dir": str(runs / f"lockstep_{plant}")}


def realtime(cycles: int, runs: pathlib.Path) -> dict:
    """Agent and selector turnaround and the loop latency of a real-time run on the GRU plant."""
    load = os.getloadavg()[0]
    _, metrics, _ = graph_run(RigConfig(plant="gru", clock="realtime", cycles=cycles), runs / "realtime_gru")
    latency = metrics["latency"]
    return {"load_average_1min": load, "cycles": metrics["engine_cycles"], "missing_cycles": metrics["missing_cycles"],
            "plant_fallback_cycles": metrics["plant_fallback_cycles"],
            "agent_turnaround_us": {agent: figures["turnaround_us"] for agent, figures in latency["agents"].items()},
            "agent_compute_time_us": {agent: figures["compute_time_us"]
                                      for agent, figures in latency["agents"].items()},
            "selector_turnaround_us": latency["selector_turnaround_us"], "loop_latency_us": latency["loop_latency_us"],
            "run_dir": str(runs / "realtime_gru")}


def measure(config: BenchConfig, runs: pathlib.Path, lockstep_runs: bool = True) -> dict:
    """The lockstep runs (if ``lockstep_runs``) and the real-time run into the folder ``runs``, their figures and
    the goals."""
    lockstep_plants = ("gru", "mabx") if lockstep_runs else ()
    result = {"config": asdict(config), "goals": GOALS, "machine": machine(),
              "lockstep": {plant: lockstep(plant, config.lockstep_cycles, runs) for plant in lockstep_plants},
              "realtime": realtime(config.realtime_cycles, runs)}
    real = result["realtime"]
    result["goals_met"] = {
        "agent_turnaround_p99_us": all(figures["p99"] <= GOALS["agent_turnaround_p99_us"]
                                       for figures in real["agent_turnaround_us"].values()),
        "selector_turnaround_p99_us": real["selector_turnaround_us"]["p99"] <= GOALS["selector_turnaround_p99_us"]}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="300 lockstep and 100 real-time cycles")
    parser.add_argument("--realtime-only", action="store_true", help="skip the lockstep runs")
    parser.add_argument("--runs", type=pathlib.Path, default=None, help="folder for the runs (must not exist)")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json", help="write the results here")
    args = parser.parse_args()
    config = QUICK if args.quick else BenchConfig()
    result = measure(config, args.runs or pathlib.Path(tempfile.mkdtemp(prefix="bench_graph_")),
                     lockstep_runs=not args.realtime_only)
    print(json.dumps({k: result[k] for k in ("lockstep", "realtime", "goals_met")}, indent=2))
    write_result(result, args.json)


if __name__ == "__main__":
    main()
