"""The MABX bridge: the engine controller's UDP cycle reports in the ROS graph, and the graph's actuation back.

``ros2 run h2df_mabx_bridge bridge_node`` with parameters ``mabx_address``,
``mabx_port``, ``local_address``, ``local_port``, ``timeout_s``, ``deadline_s``
and ``heartbeat_period_s`` (declared and described below), ``n_cycles`` (stop
after forwarding the report of this many cycles from the first one, counted by
the MABX's cycle counter, then exit with status 0, once the answer to that cycle went to the MABX or one engine
cycle passed; 0: run until stopped), and
``min_subscribers``, ``wait_for_recorder``, ``start_timeout_s``: nothing is
forwarded, and no heartbeat (which starts a virtual MABX) sent, until the
graph is ready (:class:`h2df_common.graph.StartGate`).

- Each fresh :class:`~h2df_mabx_bridge.codec.CycleReport` becomes an
  ``EngineCycle`` on ``/h2df/engine_cycle`` (``SOURCE_MABX``); when the bench
  sent a load request with it, a ``LoadReference`` (``ORIGIN_BENCH``) for the
  next cycle goes to ``/h2df/reference``.
- Each ``Actuation`` on ``/h2df/actuation`` goes to the MABX as an
  :class:`~h2df_mabx_bridge.codec.ActuationCommand` (mode ``REQUEST_FALLBACK``
  when its values are not all finite).
- A heartbeat goes to the MABX every ``heartbeat_period_s``.
- ``/diagnostics``: the receive counters and the link state once a second,
  and at once when the MABX falls silent (ERROR) or comes back.

The socket, the receive loop, the heartbeats and when the link's state is reported are
:class:`h2df_mabx_bridge.bridge_core.BridgeCore`'s; this node runs its loop in a thread of its own (it never
blocks the node) and publishes what it passes on. A bad parameter is reported in one line and the node exits
with status 2 before it binds.
"""

from __future__ import annotations

import threading

from builtin_interfaces.msg import Time
from h2df_msgs.msg import Actuation, EngineCycle, LoadReference
from h2df_common import signals
from h2df_common.diagnostics import ERROR, Health
from h2df_common.graph import (ACTUATION_TOPIC, CYCLE_QOS, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, DiagnosticsPublisher,
                              StartGate, StartGateSettings, check_parameters, create_publisher,
                              create_subscription, declare_parameter, finish, run_node)
from rclpy.node import Node

from h2df_mabx_bridge.bridge_core import BridgeConfig, BridgeCore
from h2df_mabx_bridge.codec import BOOLEAN, CYCLE_REPORT_FIELDS, CodecError, CycleReport

DIAGNOSTIC_NAME = "h2df_mabx_bridge: link"
"""``name`` of the bridge's status on /diagnostics."""
FRAME_ID = "mabx"
"""``header.frame_id`` of the published engine cycles."""
LAST_CYCLE = 2 ** 64 - 1
"""The highest cycle number of the protocol and of the messages (uint64); it has no next cycle."""
PARAMETERS = {
    "mabx_address": ("IP address of the MABX", None),
    "mabx_port": ("UDP port the MABX listens on", (1, 65535)),
    "local_address": ("address to receive on (127.0.0.1: this machine only; the rig's host IP on a bench)", None),
    "local_port": ("UDP port to receive on (the MABX sends here); 0: any free port", (0, 65535)),
    "timeout_s": ("MABX silent this long: a fault, announced on /diagnostics (ERROR), s", (0.001, None)),
    "deadline_s": ("a cycle report delayed longer than this is late and dropped, s", (0.001, None)),
    "heartbeat_period_s": ("time between heartbeats to the MABX, s", (0.001, None)),
}
"""Description and bounds of each parameter, a field of BridgeConfig of the same name."""


def cycle_messages(report: CycleReport, stamp: Time) -> tuple[EngineCycle, LoadReference | None]:
    """What the bridge publishes for a fresh ``report``, stamped ``stamp``: its ``EngineCycle`` and, when the
    bench sent a load request with it, the ``LoadReference`` for the next cycle (none after :data:`LAST_CYCLE`)."""
    cycle = EngineCycle(cycle=report.cycle, source=EngineCycle.SOURCE_MABX)
    cycle.header.stamp = stamp
    cycle.header.frame_id = FRAME_ID
    for field in CYCLE_REPORT_FIELDS:
        value = getattr(report, field.name)
        setattr(cycle, field.name, bool(value) if field.rule is BOOLEAN else value)
    if not report.load_request_valid or report.cycle == LAST_CYCLE:
        return cycle, None
    reference = LoadReference(cycle=report.cycle + 1, origin=LoadReference.ORIGIN_BENCH,
                              imep_ref_bar=report.load_request_imep_bar)
    reference.header.stamp = stamp
    return cycle, reference


class BridgeNode(Node):
    """UDP to and from the MABX on one side, ``EngineCycle``/``LoadReference``/``Actuation`` on the other."""

    def __init__(self) -> None:
        super().__init__("mabx_bridge")
        defaults = BridgeConfig()
        config = BridgeConfig(**{name: declare_parameter(self, name, getattr(defaults, name), description,
                                                         bounds=bounds)
                                 for name, (description, bounds) in PARAMETERS.items()})
        self._n_cycles = declare_parameter(self, "n_cycles", 0, "stop after forwarding this many cycles (counted "
                                           "from the first one forwarded; 0: run until stopped)", bounds=(0, None))
        gate = StartGateSettings.declare(self, ENGINE_CYCLE_TOPIC)
        check_parameters(self)
        self._last_cycle: int | None = None
        """The cycle whose report ends the run (with ``n_cycles``), once the first one is known."""
        self._last_answered = threading.Event()
        """Set once the actuation answering the last cycle was sent."""
        self._core = BridgeCore(config)
        self._cycles = create_publisher(self, EngineCycle, ENGINE_CYCLE_TOPIC, CYCLE_QOS)
        self._references = create_publisher(self, LoadReference, REFERENCE_TOPIC, CYCLE_QOS)
        self._diagnostics = DiagnosticsPublisher(self, DIAGNOSTIC_NAME,
                                                 f"mabx {config.mabx_address}:{config.mabx_port}")
        create_subscription(self, Actuation, ACTUATION_TOPIC, self._on_actuation, CYCLE_QOS)
        self._stop = threading.Event()
        self._started = threading.Event()
        self._gate = StartGate(self, self._cycles, self._started.set, gate)
        self._thread = threading.Thread(target=self._serve, name="mabx_receive", daemon=True)
        self._thread.start()
        self.get_logger().info(f"bridge {config.local_address}:{self._core.address[1]} <-> MABX "
                               f"{config.mabx_address}:{config.mabx_port}, timeout {config.timeout_s} s, "
                               f"deadline {config.deadline_s} s")

    def _on_actuation(self, actuation: Actuation) -> None:
        """Send ``actuation`` to the MABX; non-finite values ask for its base calibration instead."""
        try:
            self._core.send_actuation(actuation.cycle, actuation.answers_cycle,
                                      [getattr(actuation, name) for name in signals.ACTUATOR_FIELDS])
        except CodecError as error:
            self.get_logger().warning(f"actuation for cycle {actuation.cycle} not sent: {error}",
                                      throttle_duration_sec=1.0)
        if self._last_cycle is not None and actuation.answers_cycle >= self._last_cycle:
            self._last_answered.set()

    def _serve(self) -> None:
        """The receive thread: the core's loop, publishing what it passes on."""
        try:
            self._core.serve(self._stop, self._publish_cycle, self._publish_health, self._started)
        except Exception:
            if self.context.ok():
                raise
            # Ctrl-C shut the context down while this thread published: the node is going away.

    def _publish_cycle(self, report: CycleReport) -> None:
        if self._n_cycles and self._last_cycle is None:
            self._last_cycle = report.cycle + self._n_cycles - 1
        cycle, reference = cycle_messages(report, self.get_clock().now().to_msg())
        self._cycles.publish(cycle)
        if reference is not None:
            self._references.publish(reference)
        if self._last_cycle is not None and report.cycle >= self._last_cycle:
            self._finish()

    def _finish(self) -> None:
        """The last cycle is out: its answer is taken (for at most one engine cycle; its writer is then not left
        waiting for an acknowledgement from a reader that is gone), every subscriber acknowledged the cycle, the
        receive loop ends, the node shuts down."""
        self._last_answered.wait(signals.CYCLE_TIME_S)
        self.get_logger().info(f"forwarded cycle {self._last_cycle}, the last of {self._n_cycles}; done")
        self._stop.set()
        self.publish_status()
        finish(self)

    def _publish_health(self, health: Health, changed: bool) -> None:
        if changed and health.level == ERROR:
            self.get_logger().error(health.message)
        elif changed:
            self.get_logger().info(f"MABX talking again: {health.message}")
        self._diagnostics.publish(health)

    def publish_status(self) -> None:
        """The link's health on /diagnostics now (the receive loop publishes it once a second)."""
        self._diagnostics.publish(self._core.health(self._core.now()))

    def stop_receiving(self) -> None:
        """End the receive loop: no cycle is published after this returns."""
        self._stop.set()
        self._thread.join()


def main(args: list[str] | None = None) -> None:
    # stopped, it forwards no report after its subscribers acknowledged the last one
    run_node(BridgeNode, args, stop_producing=BridgeNode.stop_receiving, last_status=BridgeNode.publish_status)


if __name__ == "__main__":
    main()
