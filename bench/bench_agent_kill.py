"""Stalls after an agent's SIGKILL: many lockstep runs of the graph, each with TD3 killed, counted in cycles.

Each run is ``h2df rig run --plant gru`` (lockstep: the plant runs cycle k+1 as soon as its actuation came, or holds
the last one ``plant.deadline_s`` = 0.2 s after cycle k, flagged ``STATUS_FALLBACK_APPLIED``), TD3 killed with
SIGKILL once engine cycle ``--kill-at`` passed, and ``--after`` cycles after that (at the graph's lockstep pace
several seconds: longer than the 1 to 4 s after which writers to a dead reader's shared-memory port used to stall,
docs/faults.md). Measured per run, from its bag: the plant's fallback cycles (each a stall past the 0.2 s
deadline) and the longest time between two engine cycles, within :data:`NEAR_KILL` cycles of the kill and elsewhere
in the run (where only the load can stall it: a busy machine starves processes at ``nice 10``), and the decisions
after the kill that waited for the selector's 0.04 s deadline (one: the cycle TD3 did not answer; after it TD3 is
silent and not waited for).

    python bench/bench_agent_kill.py [--runs 50] [--kill-at 200] [--after 1500] [--dds h2df] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tempfile

from h2df_bringup.rig.plan import RigConfig, plan_graph
from h2df_bringup.rig.run import RigRun
from h2df_common.bag import read_messages
from h2df_common.msgtypes import message_class
from h2df_common.stamps import ns_from_stamp
from h2df_common.topics import ENGINE_CYCLE_TOPIC, MESSAGE_TYPES, SELECTOR_STATUS_TOPIC

from bench_dead_reader import DDS_SETTINGS, DDS_VARIABLES
from timing import machine, write_result

EngineCycle = message_class(MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
PLANT_DEADLINE_S, SELECTOR_DEADLINE_S = 0.2, 0.04
"""The plant's lockstep deadline and the selector's (rig.yaml's plant.deadline_s and selector.deadline_s)."""
NEAR_KILL = 50
"""Cycles from the kill on that count as near it (a stall of the kill's making came within two, one of the load's
anywhere: that is counted apart, from cycle 1 on)."""


def one_run(run_dir: pathlib.Path, kill_at: int, after: int) -> dict:
    """One run with TD3 killed after engine cycle ``kill_at``: its stalls after the kill, from the bag."""
    with RigRun(plan_graph(RigConfig(plant="gru", cycles=kill_at + after), run_dir)) as run:
        run.wait(until_cycle=kill_at, progress=False)
        run.kill("agent_td3")
        killed = run.watch.last_cycle
        run.wait(progress=False)
    cycles = {m.cycle: m for _, _, m in read_messages(run_dir / "bag", [ENGINE_CYCLE_TOPIC])}
    held = [k for k, m in cycles.items() if k > 0 and m.status_flags & EngineCycle.STATUS_FALLBACK_APPLIED]
    gap_ms = {b: (ns_from_stamp(cycles[b].header.stamp) - ns_from_stamp(cycles[a].header.stamp)) / 1e6
              for a, b in zip(sorted(cycles), sorted(cycles)[1:])}
    near = range(killed, killed + NEAR_KILL)
    waited = [s.cycle for _, _, s in read_messages(run_dir / "bag", [SELECTOR_STATUS_TOPIC])
              if s.answers_cycle >= killed and s.loop_latency_us >= 1e6 * SELECTOR_DEADLINE_S]
    return {"killed_after_cycle": killed, "cycles_after_kill": sum(k > killed for k in cycles),
            "plant_fallback_cycles_near_kill": sum(k in near for k in held),
            "plant_fallback_cycles_elsewhere": sum(k not in near for k in held),
            "longest_gap_near_kill_ms": round(max(gap_ms[k] for k in near if k in gap_ms), 1),
            "longest_gap_elsewhere_ms": round(max(g for k, g in gap_ms.items() if k not in near), 1),
            "decisions_after_kill_at_the_deadline": len(waited)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--kill-at", type=int, default=200, help="TD3 is killed once this engine cycle passed")
    parser.add_argument("--after", type=int, default=1500, help="engine cycles after the kill")
    parser.add_argument("--dds", choices=sorted(DDS_SETTINGS), default="h2df",
                        help="the DDS configuration (bench_dead_reader.DDS_SETTINGS; default %(default)s)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="folder for the runs (default: under /tmp)")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json")
    args = parser.parse_args()
    for name in DDS_VARIABLES:
        os.environ.pop(name, None)
    os.environ.update(DDS_SETTINGS[args.dds])
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    out = args.out or pathlib.Path(tempfile.mkdtemp(prefix="bench_agent_kill_"))
    runs = []
    for i in range(args.runs):
        runs.append(one_run(out / f"run{i:02d}", args.kill_at, args.after))
        print(f"run {i}: {runs[-1]}", flush=True)
    near = [i for i, r in enumerate(runs) if r["plant_fallback_cycles_near_kill"]]
    elsewhere = [i for i, r in enumerate(runs) if r["plant_fallback_cycles_elsewhere"]]
    result = {"machine": machine(), "dds": args.dds, "runs": len(runs), "kill_at": args.kill_at, "after": args.after,
              "plant_deadline_s": PLANT_DEADLINE_S, "near_kill_cycles": NEAR_KILL,
              "runs_stalled_near_the_kill": len(near), "stalled_near_the_kill": near,
              "runs_stalled_elsewhere": len(elsewhere), "stalled_elsewhere": elsewhere,
              "longest_gap_near_kill_ms": max(r["longest_gap_near_kill_ms"] for r in runs),
              "longest_gap_elsewhere_ms": max(r["longest_gap_elsewhere_ms"] for r in runs), "per_run": runs}
    print(f"{len(near)} of {len(runs)} runs stalled past the plant's {PLANT_DEADLINE_S} s deadline within "
          f"{NEAR_KILL} cycles of the kill (longest gap {result['longest_gap_near_kill_ms']} ms), {len(elsewhere)} "
          f"elsewhere (longest gap {result['longest_gap_elsewhere_ms']} ms)")
    write_result(result, args.json)


if __name__ == "__main__":
    main()
