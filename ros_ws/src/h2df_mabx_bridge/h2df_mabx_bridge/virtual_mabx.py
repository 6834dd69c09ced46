"""The virtual MABX, as a plain command (a real MABX is no ROS node) or as a ROS node; the same server either way.

Plain command, options on the command line::

    python -m h2df_mabx_bridge.virtual_mabx --port 50100 --clock lockstep --drop-fraction 0.01

It prints its status every ``--status-period-s`` and stops at Ctrl-C (or
after ``--cycles``). ROS node, the same options as parameters, its status on
``/diagnostics`` once a second (after ``cycles``, when not 0, it exits with status 0)::

    ros2 run h2df_mabx_bridge virtual_mabx --ros-args -p port:=50100 -p clock:=lockstep

The executable is a ROS node (:mod:`h2df_mabx_bridge.virtual_mabx_node`) exactly when ``--ros-args`` is on
its command line; the plain command never loads rclpy. The options are those of
:class:`~h2df_mabx_bridge.mabx_server.VirtualMabxConfig` and :class:`~h2df_mabx_bridge.faults.FaultConfig`.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Callable

from h2df_common.config import add_options
from h2df_common.stop_signals import take_stop_signals

from h2df_mabx_bridge.mabx_server import VirtualMabx, VirtualMabxConfig

DIAGNOSTIC_NAME = "h2df_mabx_bridge: virtual_mabx"
"""``name`` of the virtual MABX's status on /diagnostics."""


def start_server(config: VirtualMabxConfig, until_finished: bool, on_finished: Callable[[], None] | None = None
                 ) -> tuple[VirtualMabx, threading.Event, threading.Thread]:
    """The server, the event that stops it, and its started thread; the errors of :class:`VirtualMabx`.
    ``on_finished`` is called from that thread once the server ran its last cycle (with ``until_finished``)."""
    server = VirtualMabx(config)
    stop = threading.Event()

    def serve() -> None:
        server.serve(stop, until_finished)
        if server.finished and on_finished is not None:
            on_finished()

    thread = threading.Thread(target=serve, name="virtual_mabx", daemon=True)
    thread.start()
    return server, stop, thread


def describe(server: VirtualMabx) -> str:
    """One line about where the server listens and how it clocks."""
    address, port = server.address
    return f"virtual MABX on {address}:{port}, clock {server.config.clock}, deadline {server.config.deadline_s} s"


def run_plain(argv: list[str]) -> int:
    """The plain command: parse ``argv``, serve until Ctrl-C or the last cycle; the exit status."""
    parser = argparse.ArgumentParser(prog="virtual_mabx", description=__doc__.splitlines()[0])
    add_options(parser, VirtualMabxConfig.options())
    parser.add_argument("--status-period-s", type=float, default=5.0, help="time between status lines (default: 5)")
    args = vars(parser.parse_args(argv))
    status_period_s = args.pop("status_period_s")
    try:
        server, stop, thread = start_server(VirtualMabxConfig.from_options(args), until_finished=True)
    except (ValueError, FileNotFoundError) as error:
        print(f"virtual_mabx: error: {error}", file=sys.stderr)
        return 2
    print(describe(server), flush=True)
    try:
        while thread.is_alive():
            thread.join(status_period_s)
            print(" ".join(f"{key}={value}" for key, value in server.status().items()), flush=True)
    except KeyboardInterrupt:
        stop.set()
        thread.join()
    return 0 if stop.is_set() or server.finished else 1


def main(args: list[str] | None = None) -> None:
    """``virtual_mabx``: a ROS node when ``--ros-args`` is on the command line, else the plain command."""
    argv = sys.argv[1:] if args is None else args
    if "--ros-args" in argv:
        take_stop_signals()   # before rclpy is imported; the plain command keeps Ctrl-C as KeyboardInterrupt
        from h2df_mabx_bridge.virtual_mabx_node import main as run_as_node

        run_as_node(args)
    else:
        sys.exit(run_plain(argv))


if __name__ == "__main__":
    main()
