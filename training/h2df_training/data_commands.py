"""``h2df data ...``: import and inspect engine data."""

from __future__ import annotations

import argparse
import collections
import pathlib

from h2df_plant.bag import bag_custom_data, read_messages


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Add the ``data`` subcommands."""
    info = commands.add_parser("info", help="summarise a bag: topics, message counts, cycle range, provenance")
    info.add_argument("bag", type=pathlib.Path, help="rosbag2 directory")
    info.set_defaults(func=info_command)


def info_command(args: argparse.Namespace) -> int:
    """Print each topic's message count and cycle range, and the bag's custom metadata."""
    counts: collections.Counter[str] = collections.Counter()
    cycles: dict[str, list[int]] = {}
    for topic, _, message in read_messages(args.bag):
        counts[topic] += 1
        if hasattr(message, "cycle"):
            first_last = cycles.setdefault(topic, [message.cycle, message.cycle])
            first_last[0], first_last[1] = min(first_last[0], message.cycle), max(first_last[1], message.cycle)
    print(f"bag {args.bag}")
    for topic, count in sorted(counts.items()):
        span = f"  cycles {cycles[topic][0]}..{cycles[topic][1]}" if topic in cycles else ""
        print(f"  {topic}: {count} messages{span}")
    for key, value in bag_custom_data(args.bag).items():
        print(f"  {key}: {value}")
    return 0
