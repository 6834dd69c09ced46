"""The MABX bridge: the engine controller's UDP cycle reports in the ROS graph, and the graph's actuation back.

``ros2 run h2df_mabx_bridge bridge_node`` with parameters ``mabx_address``,
``mabx_port``, ``local_address``, ``local_port``, ``timeout_s``, ``deadline_s``
and ``heartbeat_period_s`` (declared and described below).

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

A receive thread owns the socket's read side and the
:class:`~h2df_mabx_bridge.link.ReceiveLink`: it waits on the socket for at
most ``MAX_WAIT_S`` at a time, so it never blocks the node, and only a fresh
cycle is published; a duplicate, reordered, late or invalid datagram is
counted and dropped, and while the MABX is silent nothing is published.
"""

from __future__ import annotations

import math
import select
import socket
import threading
import time

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from h2df_msgs.msg import Actuation, EngineCycle, LoadReference
from h2df_plant import signals
from h2df_plant.graph import (ACTUATION_TOPIC, CYCLE_QOS, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC,
                              run_node)
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from h2df_mabx_bridge.codec import (BOOLEAN, CYCLE_REPORT_FIELDS, ActuationCommand, CodecError, CycleReport,
                                    Heartbeat, Mode, Role, encode)
from h2df_mabx_bridge.diagnostics import ERROR, OK, diagnostic_array
from h2df_mabx_bridge.link import LinkConfig, LinkState, ReceiveLink

MAX_WAIT_S = 0.05
"""Longest the receive thread waits on the socket before it looks at heartbeats, diagnostics and shutdown."""
DIAGNOSTICS_PERIOD_S = 1.0
"""Time between two diagnostics messages."""
DIAGNOSTIC_NAME = "h2df_mabx_bridge: link"
"""``name`` of the bridge's status on /diagnostics."""
FRAME_ID = "mabx"
"""``header.frame_id`` of the published engine cycles."""
LAST_CYCLE = 2 ** 64 - 1
"""The highest cycle number of the protocol and of the messages (uint64); it has no next cycle."""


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

        def parameter(name, default, description):
            return self.declare_parameter(name, default, ParameterDescriptor(description=description)).value

        mabx_address = parameter("mabx_address", "127.0.0.1", "IP address of the MABX")
        mabx_port = parameter("mabx_port", 50100, "UDP port the MABX listens on")
        local_address = parameter("local_address", "127.0.0.1",
                                  "address to receive on (127.0.0.1: this machine only; the rig's host IP on a bench)")
        local_port = parameter("local_port", 50101, "UDP port to receive on (the MABX sends here); 0: any free port")
        timeout_s = parameter("timeout_s", 1.0, "MABX silent this long: a fault, announced on /diagnostics (ERROR)")
        deadline_s = parameter("deadline_s", 0.04, "a cycle report delayed longer than this is late and dropped, s")
        heartbeat_period_s = parameter("heartbeat_period_s", 0.5, "time between heartbeats to the MABX, s")
        if not heartbeat_period_s > 0.0:
            raise ValueError(f"heartbeat_period_s={heartbeat_period_s}: must be above 0 s")
        if not 0 < mabx_port < 65536:
            raise ValueError(f"mabx_port={mabx_port}: must be a UDP port, 1..65535")
        try:
            socket.inet_aton(mabx_address)
        except OSError:
            raise ValueError(f"mabx_address={mabx_address!r}: must be an IPv4 address such as 192.168.140.2") from None

        self._start_s = time.monotonic()
        self._link = ReceiveLink(CycleReport, Role.MABX, LinkConfig(timeout_s=timeout_s, deadline_s=deadline_s),
                                 self._now())
        self._mabx = (mabx_address, mabx_port)
        self._heartbeat_period_s = heartbeat_period_s
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._socket.bind((local_address, local_port))
        except (OSError, OverflowError) as error:
            self._socket.close()
            raise ValueError(f"cannot receive on {local_address}:{local_port} ({error}); "
                             "set local_address/local_port to a free address of this machine") from None
        self._socket.setblocking(False)
        self._send_lock = threading.Lock()
        self._sent = {"commands_sent": 0, "heartbeats_sent": 0, "send_errors": 0}

        self._cycles = self.create_publisher(EngineCycle, ENGINE_CYCLE_TOPIC, CYCLE_QOS)
        self._references = self.create_publisher(LoadReference, REFERENCE_TOPIC, CYCLE_QOS)
        self._diagnostics = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        self.create_subscription(Actuation, ACTUATION_TOPIC, self._on_actuation, CYCLE_QOS)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive_loop, name="mabx_receive", daemon=True)
        self._thread.start()
        self.get_logger().info(f"bridge {local_address}:{self._socket.getsockname()[1]} <-> MABX "
                               f"{mabx_address}:{mabx_port}, timeout {timeout_s} s, deadline {deadline_s} s")

    def _now(self) -> float:
        return time.monotonic() - self._start_s

    def _timestamp_us(self) -> int:
        return int(self._now() * 1e6)

    def _send(self, datagram: bytes, counter: str) -> None:
        with self._send_lock:
            try:
                self._socket.sendto(datagram, self._mabx)
                self._sent[counter] += 1
            except OSError:
                self._sent["send_errors"] += 1

    def _on_actuation(self, actuation: Actuation) -> None:
        """Send ``actuation`` to the MABX; non-finite values ask for its base calibration instead."""
        values = [getattr(actuation, name) for name in signals.ACTUATOR_FIELDS]
        finite = all(math.isfinite(v) for v in values)
        command = ActuationCommand(
            cycle=actuation.cycle, timestamp_us=self._timestamp_us(), answers_cycle=actuation.answers_cycle,
            **dict(zip(signals.ACTUATOR_FIELDS, values if finite else [math.nan] * len(values))),
            mode=Mode.RL_ACTIVE if finite else Mode.REQUEST_FALLBACK)
        try:
            datagram = encode(command)
        except CodecError as error:
            with self._send_lock:
                self._sent["send_errors"] += 1
            self.get_logger().warning(f"actuation for cycle {actuation.cycle} not sent: {error}",
                                      throttle_duration_sec=1.0)
            return
        self._send(datagram, "commands_sent")

    def _receive_loop(self) -> None:
        """The receive thread: datagrams in, cycles out, heartbeats and diagnostics on time."""
        try:
            self._serve()
        except Exception:
            if self.context.ok():
                raise
            # Ctrl-C shut the context down while this thread published: the node is going away.

    def _serve(self) -> None:
        next_heartbeat_s = next_diagnostics_s = 0.0
        state = LinkState.OK
        while not self._stop.is_set():
            now = self._now()
            wait = min(next_heartbeat_s, next_diagnostics_s) - now
            readable, _, _ = select.select([self._socket], [], [], min(max(wait, 0.0), MAX_WAIT_S))
            if readable:
                self._receive_all()
            now = self._now()
            if now >= next_heartbeat_s:
                next_heartbeat_s = now + self._heartbeat_period_s
                self._send(encode(Heartbeat(cycle=self._link.newest_cycle or 0, timestamp_us=self._timestamp_us(),
                                            role=Role.HOST)), "heartbeats_sent")
            new_state = self._link.state(now)
            if new_state != state:
                state = new_state
                if state == LinkState.SILENT:
                    self.get_logger().error(f"MABX {self._mabx[0]}:{self._mabx[1]} silent for "
                                            f"{self._link.silent_for_s(now):.2f} s; no engine cycle is forwarded")
                else:
                    self.get_logger().info("MABX talking again")
                next_diagnostics_s = now
            if now >= next_diagnostics_s:
                next_diagnostics_s = now + DIAGNOSTICS_PERIOD_S
                self._publish_diagnostics(now, state)

    def _receive_all(self) -> None:
        """Read every waiting datagram; publish the fresh cycle reports."""
        while True:
            try:
                datagram, _ = self._socket.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # an ICMP error from an earlier send (MABX port closed); nothing to read
                continue
            report = self._link.receive(datagram, self._now())
            if isinstance(report, CycleReport):
                self._publish_cycle(report)

    def _publish_cycle(self, report: CycleReport) -> None:
        cycle, reference = cycle_messages(report, self.get_clock().now().to_msg())
        self._cycles.publish(cycle)
        if reference is not None:
            self._references.publish(reference)

    def _publish_diagnostics(self, now: float, state: LinkState) -> None:
        counters = self._link.counters
        if state == LinkState.SILENT:
            level = ERROR
            message = (f"MABX silent for {self._link.silent_for_s(now):.1f} s "
                       f"(timeout {self._link.config.timeout_s} s); no engine cycle is forwarded")
        elif self._link.newest_cycle is None:
            level, message = OK, "no cycle from the MABX yet"
        else:
            level = OK
            message = (f"cycle {self._link.newest_cycle}, {counters.accepted} forwarded, {counters.gaps} missed, "
                       f"{counters.rejected} rejected")
        with self._send_lock:
            sent = dict(self._sent)
        values = {"state": state.value, "newest_cycle": -1 if self._link.newest_cycle is None
                  else self._link.newest_cycle, "silent_for_s": self._link.silent_for_s(now),
                  **counters.as_dict(), **sent}
        self._diagnostics.publish(diagnostic_array(self.get_clock().now().to_msg(), DIAGNOSTIC_NAME,
                                                   "mabx %s:%d" % self._mabx, level, message, values))

    def destroy_node(self) -> None:
        self._stop.set()
        self._thread.join()
        self._socket.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    run_node(BridgeNode, args)


if __name__ == "__main__":
    main()
