"""``h2df data ...``: fetch, import and inspect engine data."""

from __future__ import annotations

import argparse
import collections
import os
import pathlib

from h2df_common.bag import bag_custom_data, read_messages

from h2df_training.cli import UserError
from h2df_training.data_fetch import BASE_URL_VARIABLE, FetchError, fetch_file
from h2df_training.data_files import DATA_DIR_VARIABLE, DATA_FILES, default_data_dir, user_data_dir
from h2df_training.data_import import import_test_file


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Add the ``data`` subcommands."""
    fetch = commands.add_parser(
        "fetch", help="download the public engine data and the published MATLAB models, checked by SHA-256",
        description="Download Test_502_NoPress.mat, the published MATLAB GRU models with their normalisation "
                    "and their licence (README, Data) into DIR, each checked against the SHA-256 recorded in "
                    "h2df_training.data_files. Files already there and intact are kept; an interrupted "
                    "download resumes where it stopped.")
    fetch.add_argument("--to", type=pathlib.Path, default=user_data_dir(), metavar="DIR",
                       help="data folder to fill (default: %(default)s, where h2df looks without "
                            f"${DATA_DIR_VARIABLE})")
    fetch.add_argument("--base-url", default=os.environ.get(BASE_URL_VARIABLE), metavar="URL",
                       help="a server holding the files in the data folder's layout (URL/Test_502_NoPress.mat, "
                            f"URL/matlab_reference_model/...; default ${BASE_URL_VARIABLE}), instead of their "
                            "public repositories")
    fetch.set_defaults(func=fetch_command)

    imports = commands.add_parser(
        "import", help="a logged test-bench file (MATLAB v7.3 or v5/v7, e.g. Test_502_NoPress.mat) into an MCAP bag",
        description="Write one h2df_msgs/EngineCycle per aligned engine cycle of SRC (row filter and one-row "
                    "alignment of shared/data/h2df_engine/README.md, message units) into a new rosbag2 MCAP bag.")
    imports.add_argument("source", type=pathlib.Path, metavar="SRC.mat", help="logged test file")
    imports.add_argument("--out", type=pathlib.Path, required=True, metavar="BAG_DIR",
                         help="bag directory to create (must not exist)")
    imports.set_defaults(func=import_command)

    info = commands.add_parser("info", help="summarise a bag: topics, message counts, cycle range, provenance")
    info.add_argument("bag", type=pathlib.Path, help="rosbag2 directory")
    info.set_defaults(func=info_command)


def fetch_command(args: argparse.Namespace) -> int:
    """Fetch every data file into ``args.to``; say whether h2df finds it there or what to export."""
    try:
        args.to.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"cannot create {args.to} ({error.strerror}); choose a writable folder with --to") from None
    for file in DATA_FILES:
        try:
            downloaded = fetch_file(file, args.to, args.base_url)
        except FetchError as error:
            raise UserError(str(error)) from None
        print(f"{'downloaded' if downloaded else 'already there'}, SHA-256 checked: {args.to / file.path}")
    if default_data_dir().resolve() == args.to.resolve():
        print(f"the data is in {args.to}; h2df finds it there")
    else:
        print(f"the data is in {args.to}; to use it: export {DATA_DIR_VARIABLE}={args.to.resolve()}")
    return 0


def import_command(args: argparse.Namespace) -> int:
    """Import ``args.source`` into the new bag ``args.out``."""
    count = import_test_file(args.source, args.out)
    print(f"wrote {count} engine cycles of {args.source.name} to {args.out}")
    return 0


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
