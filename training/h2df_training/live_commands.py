"""``h2df live``: serve the running graph's topics to Foxglove over its WebSocket protocol (one command)."""

from __future__ import annotations

import argparse
import os
import pathlib


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``h2df live``."""
    from h2df_bringup.live_view import DEFAULT_HOST, DEFAULT_PORT

    parser.description = (
        "Serve every h2df topic and diagnostics of the running graph to Foxglove (the live node, "
        "h2df_bringup live_node) until Ctrl-C: in Foxglove, open a connection to ws://HOST:PORT and import the "
        "layout h2df_bringup/config/foxglove_layout.json, which opens a recorded bag (RUN_DIR/bag/*.mcap) too "
        "(docs/live_view.md).")
    parser.add_argument("--host", default=DEFAULT_HOST, help="address to serve on; 0.0.0.0 for every interface "
                                                             "(default: %(default)s, this computer only)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="WebSocket port (default: %(default)s)")
    parser.add_argument("--namespace", default="", help="the graph's namespace, e.g. /rig1 (default: the root)")
    parser.add_argument("--write-layout", type=pathlib.Path, metavar="PATH",
                        help="write the Foxglove layout to PATH and exit, without serving")
    parser.set_defaults(func=live_command)


def live_command(args: argparse.Namespace) -> int:
    """Run the live node in place of this process (its exit status is the command's), or write the layout."""
    from h2df_bringup.live_view import write_layout
    from h2df_bringup.processes import find_executable, ros_args

    if args.write_layout is not None:
        write_layout(args.write_layout)
        print(f"wrote the Foxglove layout to {args.write_layout}")
        return 0
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port {args.port}: give a TCP port, 0..65535 (0: a free one)")
    executable = str(find_executable("h2df_bringup", "live_node"))
    os.execv(executable, [executable, *ros_args({"host": args.host, "port": args.port}, namespace=args.namespace)])
