"""Stalls after an agent's SIGKILL: many lockstep runs of the graph, each with TD3 killed, counted in cycles.

Each run is ``h2df rig run --plant gru`` (lockstep: the plant runs cycle k+1 as soon as its actuation came, or holds
the last one ``plant.deadline_s`` = 0.2 s after cycle k, flagged ``STATUS_FALLBACK_APPLIED``), TD3 killed with
SIGKILL once engine cycle ``--kill-at`` passed, and ``--after`` cycles after that (at the graph's lockstep pace
several seconds: longer than the 1 to 4 s after which writers to a dead reader's shared-memory port used to stall,
docs/faults.md). Measured per run, from its bag: the plant's fallback cycles after the kill (each a stall past the
0.2 s deadline), the longest time between two engine cycles after the kill, and the decisions after it that waited
for the selector's 0.04 s deadline (one: the cycle TD3 did not answer; after it TD3 is silent and not waited for).

    python bench/bench_agent_kill.py [--runs 50] [--kill-at 200] [--after 1500] [--dds h2df] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tempfile

from h2df_bringup.rig.plan import RigConfig, plan_graph
from h2df_bringup.rig.run import RigRun
from h2df_plant.bag import message_class, read_messages
from h2df_plant.stamps import ns_from_stamp
from h2df_plant.topics import ENGINE_CYCLE_TOPIC, MESSAGE_TYPES, SELECTOR_STATUS_TOPIC

from bench_dead_reader import DDS_SETTINGS, DDS_VARIABLES
from timing import machine, write_result

EngineCycle = message_class(MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
PLANT_DEADLINE_S, SELECTOR_DEADLINE_S = 0.2, 0.04
"""The plant's lockstep deadline and the selector's (rig.yaml's plant.deadline_s and selector.deadline_s)."""


def one_run(run_dir: pathlib.Path, kill_at: int, after: int) -> dict:
    """One run with TD3 killed after engine cycle ``kill_at``: its stalls after the kill, from the bag."""
    with RigRun(plan_graph(RigConfig(plant="gru", cycles=kill_at + after), run_dir)) as run:
        run.wait(until_cycle=kill_at, progress=False)
        run.kill("agent_td3")
        killed = run.watch.last_cycle
        run.wait(progress=False)
    cycles = {m.cycle: m for _, _, m in read_messages(run_dir / "bag", [ENGINE_CYCLE_TOPIC])}
    after_kill = [cycles[k] for k in sorted(cycles) if k >= killed]
    gaps_ms = [(ns_from_stamp(b.header.stamp) - ns_from_stamp(a.header.stamp)) / 1e6
               for a, b in zip(after_kill, after_kill[1:])]
    waited = [s.cycle for _, _, s in read_messages(run_dir / "bag", [SELECTOR_STATUS_TOPIC])
              if s.answers_cycle >= killed and s.loop_latency_us >= 1e6 * SELECTOR_DEADLINE_S]
    return {"killed_after_cycle": killed, "cycles_after_kill": len(after_kill),
            "plant_fallback_cycles_after_kill": sum(bool(m.status_flags & EngineCycle.STATUS_FALLBACK_APPLIED)
                                                    for m in after_kill[1:]),
            "longest_gap_after_kill_ms": round(max(gaps_ms), 1),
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
    stalled = [i for i, r in enumerate(runs) if r["plant_fallback_cycles_after_kill"]]
    result = {"machine": machine(), "dds": args.dds, "runs": len(runs), "kill_at": args.kill_at, "after": args.after,
              "plant_deadline_s": PLANT_DEADLINE_S, "runs_with_a_stall_past_the_deadline": len(stalled),
              "stalled_runs": stalled, "longest_gap_after_kill_ms": max(r["longest_gap_after_kill_ms"] for r in runs),
              "per_run": runs}
    print(f"{len(stalled)} of {len(runs)} runs stalled past the plant's {PLANT_DEADLINE_S} s deadline after the kill; "
          f"longest gap between two engine cycles after it: {result['longest_gap_after_kill_ms']} ms")
    write_result(result, args.json)


if __name__ == "__main__":
    main()
