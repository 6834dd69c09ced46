"""``h2df rig ...``: run the node graph, and drive the test bench (or the virtual one) through the MABX bridge."""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

from h2df_bringup.rig.plan import RigConfig, plan_graph
from h2df_common.config import add_options, from_options, option_fields
from h2df_common.topics import BAG_DIR

from h2df_training.cli import UserError
from h2df_training.excitation import ExcitationConfig, SysidConfig


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Add the ``rig`` subcommands."""
    run = commands.add_parser(
        "run", help="run the closed-loop node graph: plant, agents, selector, reference, recorder",
        description="Start the node graph as processes (recorder, one agent_node per agent, the selector, the "
                    "reference node, then the source: the GRU plant, a replayed bag, or the MABX bridge with a "
                    "virtual MABX unless --mabx-address names a real one), run it for --cycles engine cycles, "
                    "stop it, and report the run: RUN_DIR/bag/ (MCAP), config.json, logs/, metrics.json and "
                    "plots. Parameters come from the parameter YAML (default: h2df_bringup's config/rig.yaml), "
                    "then from these options, then from --set. Ctrl-C ends the run early; what was recorded "
                    "is kept and reported.")
    add_options(run, option_fields(RigConfig))
    run.add_argument("--out", type=pathlib.Path, help="run directory to create; none: runs/rig-PLANT-TIME")
    run.set_defaults(func=run_command)

    compare = commands.add_parser(
        "compare", help="one table of several reported runs (IMEP RMSE, limits, missing cycles, sources, latency)",
        description="Print a table with one row per run directory, from its metrics.json (`h2df rig run` and "
                    "`h2df report` write it): cycles, missing cycles, cycles above a hard limit, IMEP RMSE, mean "
                    "NOx, the share of each source and the p99 turnarounds.")
    compare.add_argument("runs", nargs="+", type=pathlib.Path, metavar="RUN_DIR", help="reported run directories")
    compare.set_defaults(func=compare_command)

    sysid = commands.add_parser(
        "sysid", help="system identification: excite the rig with pseudo-random holds and record every cycle",
        description="Drive the rig over the MABX link (the bridge's protocol, heartbeats and checks) with "
                    "amplitude-modulated pseudo-random holds inside the actuator bounds (backing off when an output "
                    "passes its soft limit) and record every cycle to a new MCAP bag that `h2df plant fit --data` "
                    "takes; each cycle and command is published on the graph's topics too. Without --mabx-address "
                    "a virtual MABX runs on this machine.")
    defaults = SysidConfig()
    sysid.add_argument("--cycles", type=int, default=defaults.cycles, help="cycles to record (default %(default)s)")
    sysid.add_argument("--out", type=pathlib.Path, required=True, help="bag directory to create (must not exist)")
    sysid.add_argument("--seed", type=int, default=defaults.seed, help="seed of the excitation and virtual engine")
    sysid.add_argument("--mean-hold", type=float, default=ExcitationConfig().mean_hold_cycles,
                       help="average cycles per hold (default %(default)s)")
    sysid.add_argument("--mabx-address", default="", help="a real MABX's IP address (default: a virtual MABX)")
    sysid.add_argument("--mabx-port", type=int, default=defaults.mabx_port, help="a real MABX's UDP port")
    sysid.add_argument("--local-address", default=defaults.local_address,
                       help="with a real MABX: this computer's address on the rig's network (default %(default)s)")
    sysid.add_argument("--local-port", type=int, default=defaults.local_port,
                       help="with a real MABX: the UDP port it sends its reports to (default %(default)s)")
    sysid.set_defaults(func=sysid_command)


def sysid_command(args: argparse.Namespace) -> int:
    """Run the identification and print its summary."""
    from h2df_training.sysid import run_sysid   # rclpy loads only for the runs, not for the plan or the parser

    config = SysidConfig(cycles=args.cycles, seed=args.seed, mabx_address=args.mabx_address,
                         mabx_port=args.mabx_port, local_address=args.local_address, local_port=args.local_port,
                         excitation=dataclasses.replace(ExcitationConfig(), mean_hold_cycles=args.mean_hold))
    summary = run_sysid(config, args.out)
    print(f"recorded {summary['cycles']} cycles from the {summary['rig']} in {summary['seconds']} s "
          f"({summary['cycles'] / max(summary['seconds'], 1e-9):.0f} cycles/s) into {args.out}")
    print(f"cycle gaps: {summary['gaps']}, range stops: {summary['range_stops']}")
    return 0


def run_command(args: argparse.Namespace) -> int:
    """Run the graph, report it and print where the run lies and a summary; 1 if an agent died on the way, or the
    bag misses cycles of a topic or a decision's inputs."""
    from h2df_bringup.rig.run import NodeDied, RigRun   # rclpy loads only for the runs
    from h2df_training.report import format_summary, report_run

    out = args.out or pathlib.Path("runs") / f"rig-{args.plant}-{time.strftime('%Y%m%d-%H%M%S')}"
    config = from_options(RigConfig, args)
    plan = plan_graph(config, out)
    print(f"rig: {plan.source} ({config.clock}), agents {' '.join(config.agents)}"
          f"{f', forced {config.force}' if config.force else ''}, {plan.cycles or 'unlimited'} cycles -> {out}")
    interrupted = False
    try:
        with RigRun(plan) as run:
            try:
                run.wait()
            except KeyboardInterrupt:
                interrupted = True
    except (NodeDied, TimeoutError, ValueError, FileExistsError) as error:
        keeps = f"\n{out} keeps what was recorded: `h2df report {out}`" if (out / BAG_DIR).is_dir() else ""
        raise UserError(f"{error}{keeps}") from None
    metrics = report_run(out)
    print(f"\nthe run is in {out} (bag/, config.json, logs/, metrics.json, report.png); "
          f"{run.watch.cycles_seen} cycles in {run.seconds:.1f} s")
    print(format_summary(metrics))
    for name, cycle in run.deaths.items():
        print(f"warning: {name} exited at cycle {cycle}; its log: {run.nodes[name].log}")
    if interrupted:
        print("interrupted: the run ended early")
        return 130
    return 1 if run.deaths or metrics["missing_by_topic"] or metrics["decisions_with_missing_inputs"] else 0


COMPARE_COLUMNS = ("run", "cycles", "missing", "above hard limit", "IMEP RMSE [bar]", "NOx mean [ppm]", "sources",
                   "agent p99 [us]", "selector p99 [us]")


def compare_row(name: str, metrics: dict) -> list[str]:
    """One row of ``h2df rig compare`` for a run's report metrics."""
    latency = metrics["latency"]
    agents = latency["agents"] or {}
    selector = latency["selector_turnaround_us"]
    rmse = metrics["imep_rmse_bar"]
    return [name, str(metrics["engine_cycles"]), str(metrics["missing_cycles"]),
            str(metrics["cycles_above_any_hard_limit"]), "n/a" if rmse is None else f"{rmse:.3f}",
            f"{metrics['nox_ppm_mean']:.0f}",
            " ".join(f"{source} {figures['share']:.0%}" for source, figures in metrics["sources"].items()),
            " ".join(f"{agent} {figures['turnaround_us']['p99']:.0f}" for agent, figures in agents.items()) or "-",
            "-" if selector is None else f"{selector['p99']:.0f}"]


def compare_command(args: argparse.Namespace) -> int:
    """Print the table of the runs' metrics."""
    rows = [list(COMPARE_COLUMNS)]
    for run_dir in args.runs:
        path = run_dir / "metrics.json"
        if not path.is_file():
            raise UserError(f"{path} does not exist; report the run first: h2df report {run_dir}")
        rows.append(compare_row(run_dir.name, json.loads(path.read_text())))
    widths = [max(len(row[i]) for row in rows) for i in range(len(COMPARE_COLUMNS))]
    for row in rows:
        print("  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip())
    return 0
