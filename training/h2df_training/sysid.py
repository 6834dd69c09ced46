"""The system-identification run: excite the rig over the MABX link and record every cycle.

The paper's step 1. ``run_sysid`` starts a virtual MABX in lockstep as a process (unless a real MABX's address is
given) and runs the MABX link itself with the bridge's core (:class:`h2df_mabx_bridge.bridge_core.BridgeCore`: the
codec, the receive link's checks, heartbeats and timeouts). Each fresh cycle report k is answered at once with the
excitation's actuation for k+1; then the cycle, as the bridge node publishes it (an ``EngineCycle``), and the
command (an ``Actuation``) are written to the bag and published on the graph's topics, the link's health on
``/diagnostics`` once a second, for a live view or ``ros2 topic echo``. No DDS hop lies inside the cycle, and the
MABX runs cycle k+1 while this process records k. The bag is what ``h2df plant fit --data`` takes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import pathlib
import threading
import time

import numpy as np
import rclpy
from h2df_bringup.processes import find_executable, free_udp_port, running
from h2df_msgs.msg import Actuation, EngineCycle
from h2df_common import signals
from h2df_common.bag import BagWriter
from h2df_common.diagnostics import Health
from h2df_common.graph import ACK_TIMEOUT_S, CYCLE_QOS, DiagnosticsPublisher, create_publisher, wait_for_acks
from h2df_common.topics import ACTUATION_TOPIC, ENGINE_CYCLE_TOPIC, MESSAGE_TYPES
from h2df_mabx_bridge.bridge_core import BridgeConfig, BridgeCore
from h2df_mabx_bridge.bridge_node import DIAGNOSTIC_NAME, cycle_messages
from h2df_mabx_bridge.codec import CycleReport
from rclpy.node import Node
from rclpy.serialization import serialize_message
from tqdm import tqdm

from h2df_training.excitation import Excitation, SysidConfig

AGENT_NAME = "sysid"
"""``Actuation.agent`` of the excitation's commands."""


class SysidDriver:
    """The run's work per cycle report: the answer to the MABX, the bag, the graph's topics and the progress."""

    def __init__(self, config: SysidConfig, writer: BagWriter, core: BridgeCore, node: Node, progress: tqdm) -> None:
        self._config, self._writer, self._core, self._node, self._progress = config, writer, core, node, progress
        self._excitation = Excitation(config.excitation, seed=config.seed)
        self._cycles = create_publisher(node, EngineCycle, ENGINE_CYCLE_TOPIC, CYCLE_QOS)
        self._commands = create_publisher(node, Actuation, ACTUATION_TOPIC, CYCLE_QOS)
        mabx = core.config
        self._diagnostics = DiagnosticsPublisher(node, DIAGNOSTIC_NAME, f"mabx {mabx.mabx_address}:{mabx.mabx_port}")
        self.stop = threading.Event()
        """Set once the run has its cycles: the link's loop ends."""
        self.recorded = 0
        self.gaps = 0
        self._last_cycle: int | None = None
        self._last_progress_s = time.monotonic()

    @property
    def range_stops(self) -> int:
        """Times the excitation backed off because an output passed its stop limit."""
        return self._excitation.range_stops

    def on_cycle(self, report: CycleReport) -> None:
        """Answer cycle report k with the excitation's actuation for k+1, then record and publish both."""
        received = self._node.get_clock().now()
        u, _ = self._excitation.next_actuation(np.array([getattr(report, f) for f in signals.OUTPUT_FIELDS]))
        self._core.send_actuation(report.cycle + 1, report.cycle, u)
        sent = self._node.get_clock().now()
        cycle, _ = cycle_messages(report, received.to_msg())
        command = Actuation(cycle=report.cycle + 1, answers_cycle=report.cycle, source=Actuation.SOURCE_AGENT,
                            agent=AGENT_NAME)
        command.header.stamp = sent.to_msg()
        for name, value in zip(signals.ACTUATOR_FIELDS, u):
            setattr(command, name, float(value))
        for topic, publisher, stamp, message in ((ENGINE_CYCLE_TOPIC, self._cycles, received, cycle),
                                                 (ACTUATION_TOPIC, self._commands, sent, command)):
            raw = serialize_message(message)
            self._writer.write_raw(topic, stamp.nanoseconds, raw)
            publisher.publish(raw)
        if self._last_cycle is not None and report.cycle != self._last_cycle + 1:
            self.gaps += 1
        self._last_cycle = report.cycle
        self.recorded += 1
        self._last_progress_s = time.monotonic()
        self._progress.update(1)
        if self.recorded >= self._config.cycles:
            self.stop.set()

    def finish(self) -> None:
        """The link's last health on the graph, then until every subscriber (a live view, a recorder) acknowledged
        what the run published, at most ``ACK_TIMEOUT_S``."""
        self._diagnostics.publish(self._core.health(self._core.now()))
        wait_for_acks(self._node, ACK_TIMEOUT_S)

    def on_health(self, health: Health, changed: bool) -> None:
        """Publish the link's health; ``TimeoutError`` once no cycle came for ``stall_timeout_s``."""
        self._diagnostics.publish(health)
        if time.monotonic() - self._last_progress_s > self._config.stall_timeout_s:
            local = self._core.address
            raise TimeoutError(f"no engine cycle for {self._config.stall_timeout_s} s after {self.recorded} cycles "
                               f"({health.message}); is the MABX running, and does it send to {local[0]}:{local[1]}?")


def run_sysid(config: SysidConfig, out: pathlib.Path, log_dir: pathlib.Path | None = None) -> dict:
    """Record ``config.cycles`` cycles into the new bag ``out``; return a summary (also in the bag's metadata).

    Raises ``FileExistsError`` if ``out`` exists, ``ValueError`` if the local address cannot be bound, and
    ``TimeoutError`` when the rig stops answering for ``stall_timeout_s`` (the bag keeps what arrived).
    """
    out = pathlib.Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; a bag is never overwritten: choose another --out")
    if config.cycles < 1:
        raise ValueError(f"cycles={config.cycles}: record at least one cycle")
    log_dir = log_dir or out.parent
    virtual = not config.mabx_address
    mabx_port = free_udp_port() if virtual else config.mabx_port
    # A report is late (and dropped) only after the MABX's own wait for its answer, not the graph's 40 ms: in an
    # identification run a report this process took longer to read is still a measured cycle.
    link = BridgeConfig(mabx_address=config.mabx_address or "127.0.0.1", mabx_port=mabx_port,
                        local_address=config.local_address,
                        local_port=free_udp_port() if virtual else config.local_port,
                        timeout_s=max(1.0, 2 * config.deadline_s), deadline_s=config.deadline_s)
    rig = (f"virtual MABX (lockstep, seed {config.seed}) on 127.0.0.1:{mabx_port}" if virtual
           else f"MABX at {config.mabx_address}:{config.mabx_port}")
    custom = {"recording": "h2df rig sysid", "rig": rig,
              "config": json.dumps(dataclasses.asdict(config), default=str)}

    virtual_mabx = [str(find_executable("h2df_mabx_bridge", "virtual_mabx")), "--port", str(mabx_port),
                    "--clock", "lockstep", "--deadline-s", str(config.deadline_s), "--seed", str(config.seed)]
    core = BridgeCore(link)   # bound first: an address it cannot bind leaves no bag behind
    rclpy.init()
    started = time.monotonic()
    try:
        with BagWriter(out, custom_data=custom) as writer:
            writer.add_topic(ENGINE_CYCLE_TOPIC, MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
            writer.add_topic(ACTUATION_TOPIC, MESSAGE_TYPES[ACTUATION_TOPIC])
            # Never spun: it only publishes (the run's loop is the link's), so it serves no parameters either.
            node = rclpy.create_node("h2df_sysid", start_parameter_services=False)
            with (running(virtual_mabx, log_dir / "virtual_mabx.log") if virtual else contextlib.nullcontext()), \
                    tqdm(total=config.cycles, unit="cycle", desc="sysid", disable=None) as progress:
                driver = SysidDriver(config, writer, core, node, progress)
                core.serve(driver.stop, driver.on_cycle, driver.on_health)
            driver.finish()
            node.destroy_node()
            summary = {"cycles": driver.recorded, "gaps": driver.gaps, "range_stops": driver.range_stops,
                       "seconds": round(time.monotonic() - started, 2), "rig": rig,
                       "link": core.link.counters.as_dict()}
            writer.set_custom_data("summary", json.dumps(summary))
    finally:
        core.close()
        rclpy.try_shutdown()
    return summary
