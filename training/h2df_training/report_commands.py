"""``h2df report RUN_DIR``: a run's bag as ``metrics.json`` and plots (one command, no subcommands)."""

from __future__ import annotations

import argparse
import pathlib
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``h2df report``."""
    parser.description = (
        "Read RUN_DIR/bag (a node-graph run, a validation run, any rosbag2 bag of h2df engine cycles) and write "
        "RUN_DIR/metrics.json (missing cycles, tracking, limits, emissions, fuel, share of cycles per source, "
        "plant fallback cycles, shield interventions, decisions whose inputs the bag lacks, agent and selector "
        "latencies) and RUN_DIR/report.png "
        "(reference and IMEP, actuations, NOx, soot and MPRR against their limits, the active source), plus "
        "latency.png where the bag has latencies. A bag whose recorder was killed mid-write is recovered first.")
    parser.add_argument("run_dir", type=pathlib.Path, metavar="RUN_DIR", help="run directory holding bag/")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="PATH",
                        help="also write the metrics here (the only place when RUN_DIR/metrics.json is another "
                             "command's, e.g. validation's)")
    parser.set_defaults(func=report_command)


def report_command(args: argparse.Namespace) -> int:
    """Report the run and print a summary; 1 if the bag misses cycles of a topic or a decision's inputs."""
    from h2df_training.report import describe_missing, format_summary, metrics_targets, report_run

    targets = metrics_targets(args.run_dir, args.json)
    metrics = report_run(args.run_dir, args.json)
    if metrics["recovered_bytes"]:
        print(f"recovered the bag: cut {metrics['recovered_bytes']} bytes of a torn last write")
    print(format_summary(metrics))
    print(f"wrote {', '.join(str(t) for t in targets)} and the plots in {args.run_dir}")
    if metrics["missing_by_topic"]:
        print(f"h2df report: error: the bag misses cycles of topics it holds "
              f"({describe_missing(metrics['missing_by_topic'])})", file=sys.stderr)
    return 1 if metrics["missing_by_topic"] or metrics["decisions_with_missing_inputs"] else 0
