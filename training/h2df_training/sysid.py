"""The system-identification run: excite the rig through the MABX bridge and record every cycle.

The paper's step 1. ``run_sysid`` starts the bridge node (and, unless a real
MABX address is given, a virtual MABX in lockstep) as processes, then drives
them from a small ROS node in this process: each ``EngineCycle`` k is written
to the bag as it arrived (CDR, untouched) and answered with the excitation's
``Actuation`` for cycle k+1, which is recorded too. The bag is what
``h2df plant fit --data`` takes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import pathlib
import time

import numpy as np
import rclpy
from h2df_bringup.processes import find_executable, free_udp_port, ros_run, running
from h2df_msgs.msg import Actuation, EngineCycle
from h2df_common import signals
from h2df_common.bag import BagWriter
from h2df_common.graph import CYCLE_QOS, create_publisher, create_subscription, prepare_to_spin
from h2df_common.topics import ACTUATION_TOPIC, ENGINE_CYCLE_TOPIC, MESSAGE_TYPES
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message, serialize_message
from tqdm import tqdm

from h2df_training.excitation import Excitation, SysidConfig

AGENT_NAME = "sysid"
"""``Actuation.agent`` of the excitation's commands."""


class SysidDriver:
    """The ROS side of the run: records cycles, answers each with the next excitation step."""

    def __init__(self, config: SysidConfig, writer: BagWriter) -> None:
        self.node = rclpy.create_node("h2df_sysid")
        self._config, self._writer = config, writer
        self._excitation = Excitation(config.excitation, seed=config.seed)
        self._publisher = create_publisher(self.node, Actuation, ACTUATION_TOPIC, CYCLE_QOS)
        create_subscription(self.node, EngineCycle, ENGINE_CYCLE_TOPIC, self._on_cycle, CYCLE_QOS, raw=True)
        prepare_to_spin(self.node)
        self.executor = SingleThreadedExecutor()
        """Spins the node as ``run_node`` spins the graph's (``spin_once()`` returns at least every ``WAKE_S``); its
        own: ``rclpy.spin_once`` would add it to the global executor and remove it again on every call."""
        self.executor.add_node(self.node)
        self.recorded = 0
        self.gaps = 0
        self._last_cycle: int | None = None

    @property
    def range_stops(self) -> int:
        """Times the excitation backed off because an output passed its stop limit."""
        return self._excitation.range_stops

    def _on_cycle(self, raw: bytes) -> None:
        if self.recorded >= self._config.cycles:
            return
        now_ns = time.time_ns()
        cycle = deserialize_message(raw, EngineCycle)
        if self._last_cycle is not None and cycle.cycle != self._last_cycle + 1:
            self.gaps += 1
        self._last_cycle = cycle.cycle
        self._writer.write_raw(ENGINE_CYCLE_TOPIC, now_ns, raw)
        self.recorded += 1
        outputs = np.array([getattr(cycle, f) for f in signals.OUTPUT_FIELDS])
        u, _ = self._excitation.next_actuation(outputs)
        command = Actuation(cycle=cycle.cycle + 1, answers_cycle=cycle.cycle, source=Actuation.SOURCE_AGENT,
                            agent=AGENT_NAME)
        command.header.stamp = self.node.get_clock().now().to_msg()
        for name, value in zip(signals.ACTUATOR_FIELDS, u):
            setattr(command, name, float(value))
        raw_command = serialize_message(command)
        self._publisher.publish(raw_command)
        self._writer.write_raw(ACTUATION_TOPIC, time.time_ns(), raw_command)   # the bytes published


def run_sysid(config: SysidConfig, out: pathlib.Path, log_dir: pathlib.Path | None = None) -> dict:
    """Record ``config.cycles`` cycles into the new bag ``out``; return a summary (also in the bag's metadata).

    Raises ``FileExistsError`` if ``out`` exists and ``TimeoutError`` when the
    rig stops answering for ``stall_timeout_s`` (the bag keeps what arrived).
    """
    out = pathlib.Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; a bag is never overwritten: choose another --out")
    if config.cycles < 1:
        raise ValueError(f"cycles={config.cycles}: record at least one cycle")
    log_dir = log_dir or out.parent
    virtual = not config.mabx_address
    mabx_port = free_udp_port() if virtual else config.mabx_port
    bridge = {"mabx_address": config.mabx_address or "127.0.0.1", "mabx_port": mabx_port,
              "local_port": free_udp_port(), "timeout_s": max(1.0, 2 * config.deadline_s)}
    rig = (f"virtual MABX (lockstep, seed {config.seed}) on 127.0.0.1:{mabx_port}" if virtual
           else f"MABX at {config.mabx_address}:{config.mabx_port}")
    custom = {"recording": "h2df rig sysid", "rig": rig,
              "config": json.dumps(dataclasses.asdict(config), default=str)}

    virtual_mabx = [str(find_executable("h2df_mabx_bridge", "virtual_mabx")), "--port", str(mabx_port),
                    "--clock", "lockstep", "--deadline-s", str(config.deadline_s), "--seed", str(config.seed)]
    rclpy.init()
    started = time.monotonic()
    try:
        with BagWriter(out, custom_data=custom) as writer:
            writer.add_topic(ENGINE_CYCLE_TOPIC, MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
            writer.add_topic(ACTUATION_TOPIC, MESSAGE_TYPES[ACTUATION_TOPIC])
            driver = SysidDriver(config, writer)
            with (running(virtual_mabx, log_dir / "virtual_mabx.log") if virtual else contextlib.nullcontext()), \
                    ros_run("h2df_mabx_bridge", "bridge_node", bridge, log_dir):
                _drive(driver, config)
            driver.executor.shutdown()
            driver.node.destroy_node()
            summary = {"cycles": driver.recorded, "gaps": driver.gaps, "range_stops": driver.range_stops,
                       "seconds": round(time.monotonic() - started, 2), "rig": rig}
            writer.set_custom_data("summary", json.dumps(summary))
    finally:
        rclpy.try_shutdown()
    return summary


def _drive(driver: SysidDriver, config: SysidConfig) -> None:
    """Spin until the run has its cycles, with a progress bar; ``TimeoutError`` on a stalled rig."""
    last_progress, last_count = time.monotonic(), 0
    with tqdm(total=config.cycles, unit="cycle", desc="sysid", disable=None) as bar:
        while driver.recorded < config.cycles:
            driver.executor.spin_once()
            if driver.recorded != last_count:
                bar.update(driver.recorded - last_count)
                last_progress, last_count = time.monotonic(), driver.recorded
            elif time.monotonic() - last_progress > config.stall_timeout_s:
                raise TimeoutError(f"no engine cycle for {config.stall_timeout_s} s after {driver.recorded} cycles; "
                                   "is the MABX running and the bridge's address right?")
