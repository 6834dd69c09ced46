"""The virtual MABX, as a plain command (a real MABX is no ROS node) or as a ROS node; the same server either way.

Plain command, options on the command line::

    python -m h2df_mabx_bridge.virtual_mabx --port 50100 --clock lockstep --drop-fraction 0.01

It prints its status every ``--status-period-s`` and stops at Ctrl-C (or
after ``--cycles``). ROS node, the same options as parameters, its status on
``/diagnostics`` once a second (after ``cycles`` it idles, sending heartbeats)::

    ros2 run h2df_mabx_bridge virtual_mabx --ros-args -p port:=50100 -p clock:=lockstep

The executable is a ROS node exactly when ``--ros-args`` is on its command
line. The options are those of :class:`~h2df_mabx_bridge.mabx_server.VirtualMabxConfig`
and :class:`~h2df_mabx_bridge.faults.FaultConfig`.
"""

from __future__ import annotations

import argparse
import sys
import threading

from diagnostic_msgs.msg import DiagnosticArray
from h2df_plant.graph import DIAGNOSTICS_TOPIC, run_node
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from h2df_mabx_bridge.diagnostics import ERROR, OK, WARN, diagnostic_array
from h2df_mabx_bridge.faults import HELP
from h2df_mabx_bridge.mabx_server import VirtualMabx, VirtualMabxConfig

DIAGNOSTIC_NAME = "h2df_mabx_bridge: virtual_mabx"
"""``name`` of the virtual MABX's status on /diagnostics."""


def start_server(config: VirtualMabxConfig, until_finished: bool) -> tuple[VirtualMabx, threading.Event,
                                                                            threading.Thread]:
    """The server, the event that stops it, and its started thread; the errors of :class:`VirtualMabx`."""
    server = VirtualMabx(config)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop, until_finished), name="virtual_mabx", daemon=True)
    thread.start()
    return server, stop, thread


def describe(server: VirtualMabx) -> str:
    """One line about where the server listens and how it clocks."""
    address, port = server.address
    return f"virtual MABX on {address}:{port}, clock {server.config.clock}, deadline {server.config.deadline_s} s"


class VirtualMabxNode(Node):
    """The server in a thread of its own; its status on /diagnostics once a second."""

    def __init__(self) -> None:
        super().__init__("virtual_mabx")
        values = {option.name: self.declare_parameter(
            option.name, option.default, ParameterDescriptor(description=option.metadata[HELP])).value
            for option in VirtualMabxConfig.options()}
        self._server, self._stop, self._thread = start_server(VirtualMabxConfig.from_options(values),
                                                              until_finished=False)
        self._diagnostics = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        self.create_timer(1.0, self._publish_status)
        self.get_logger().info(describe(self._server))

    def _publish_status(self) -> None:
        status = self._server.status()
        level = OK if status["host_link"] == "ok" else WARN
        message = (f"{status['cycles']} cycles, {status['fallback_cycles']} on the base calibration, "
                   f"host link {status['host_link']}")
        if not (self._thread.is_alive() or status["finished"]):
            level, message = ERROR, "the server stopped with an error; see the node's log"
        self._diagnostics.publish(diagnostic_array(self.get_clock().now().to_msg(), DIAGNOSTIC_NAME,
                                                   "virtual_mabx %s:%d" % self._server.address, level, message,
                                                   status))

    def destroy_node(self) -> None:
        self._stop.set()
        self._thread.join()
        super().destroy_node()


def run_plain(argv: list[str]) -> int:
    """The plain command: parse ``argv``, serve until Ctrl-C or the last cycle; the exit status."""
    parser = argparse.ArgumentParser(prog="virtual_mabx", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for option in VirtualMabxConfig.options():
        parser.add_argument("--" + option.name.replace("_", "-"), dest=option.name, type=type(option.default),
                            default=option.default, help=option.metadata[HELP])
    parser.add_argument("--status-period-s", type=float, default=5.0, help="time between status lines")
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
        run_node(VirtualMabxNode, args)
    else:
        sys.exit(run_plain(argv))


if __name__ == "__main__":
    main()
