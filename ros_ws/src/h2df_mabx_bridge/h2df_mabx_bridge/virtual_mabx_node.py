"""The virtual MABX as a ROS node: the server of :mod:`h2df_mabx_bridge.virtual_mabx` in a thread of its own, its
options as parameters and its status on ``/diagnostics`` once a second, and once more as it stops (the bag ends
with its final counters); after ``cycles`` (when not 0) it exits with
status 0, which ends a rig run or a launch, unless ``idle_when_finished`` (then it answers with heartbeats until
stopped, as an idle MABX does)::

    ros2 run h2df_mabx_bridge virtual_mabx --ros-args -p port:=50100 -p clock:=lockstep
"""

from __future__ import annotations

from h2df_common.config import HELP
from h2df_common.diagnostics import ERROR, OK, WARN, Health
from h2df_common.graph import DiagnosticsPublisher, check_parameters, declare_parameter, finish, run_node
from rclpy.node import Node

from h2df_mabx_bridge.mabx_server import VirtualMabxConfig
from h2df_mabx_bridge.virtual_mabx import DIAGNOSTIC_NAME, describe, start_server


class VirtualMabxNode(Node):
    """The server in a thread of its own; its status on /diagnostics once a second."""

    def __init__(self) -> None:
        super().__init__("virtual_mabx")
        values = {option.name: declare_parameter(self, option.name, option.default, option.metadata[HELP])
                  for option in VirtualMabxConfig.options()}
        idle = declare_parameter(self, "idle_when_finished", False, "after its cycles, answer with heartbeats until "
                                 "stopped instead of exiting")
        check_parameters(self)
        config = VirtualMabxConfig.from_options(values)
        self._server, self._stop, self._thread = start_server(config, until_finished=config.cycles > 0 and not idle,
                                                              on_finished=self._finish)
        self._diagnostics = DiagnosticsPublisher(self, DIAGNOSTIC_NAME, "virtual_mabx %s:%d" % self._server.address)
        self.create_timer(1.0, self.publish_status)
        self.get_logger().info(describe(self._server))

    def _finish(self) -> None:
        """The last cycle ran (from the server's thread): the status once more, then the node ends."""
        self.publish_status()
        self.get_logger().info(f"ran {self._server.config.cycles} cycles; done")
        finish(self)

    def publish_status(self) -> None:
        """The server's status on /diagnostics now."""
        status = self._server.status()
        level = OK if status["host_link"] == "ok" else WARN
        message = (f"{status['cycles']} cycles, {status['fallback_cycles']} on the base calibration, "
                   f"host link {status['host_link']}")
        if not (self._thread.is_alive() or status["finished"]):
            level, message = ERROR, "the server stopped with an error; see the node's log"
        self._diagnostics.publish(Health(level, message, status))

    def stop_server(self) -> None:
        """Stop the server's thread, which closes its socket; the last thing the node does."""
        self._stop.set()
        self._thread.join()


def main(args: list[str] | None = None) -> None:
    run_node(VirtualMabxNode, args, last_status=VirtualMabxNode.publish_status, release=VirtualMabxNode.stop_server)
