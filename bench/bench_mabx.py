"""The MABX link's goals: lockstep cycles per second over UDP through the bridge, and a million bad datagrams survived.

(a) Lockstep. The virtual MABX (the plain command, ``--clock lockstep``) and
the bridge node run as processes on free loopback ports; this process is a
ROS node that answers every ``EngineCycle`` k with an ``Actuation`` for
k+1. Goal: at least 1,000 cycles/s with no cycle lost: every cycle reaches
the graph once, in order, and every cycle after the first applied the
host's command (none ran on the base calibration for want of a command).
The same loop without ROS (this process speaks UDP to the virtual MABX
through a ``ReceiveLink``) is measured too: the ceiling of the protocol,
the server and the engine.

(b) Fuzz. ``--datagrams`` datagrams through the bridge's receive path, as
``bench_fuzz.py`` makes them (random and mutated bytes, valid datagrams with
invalid or extreme values, the wrong role or direction, duplicates, reorders,
late ones). Goal: no exception, every datagram counted where its kind belongs.

    python bench/bench_mabx.py [--quick] [--json OUT.json]

``--quick`` runs 1,000 lockstep cycles and 50,000 datagrams instead of
10,000 and 1,000,000.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from h2df_bringup.processes import free_udp_port, ros_run, stop
from h2df_msgs.msg import Actuation, EngineCycle
from h2df_common import signals
from h2df_common.graph import (ACTUATION_TOPIC, CYCLE_QOS, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, create_publisher,
                               create_subscription, prepare_to_spin)
from tqdm import tqdm

from h2df_mabx_bridge import bridge_node
from h2df_mabx_bridge.codec import ActuationCommand, CycleReport, Heartbeat, Mode, Role, encode
from h2df_common.diagnostics import values_of
from h2df_common.executor import LeanExecutor
from h2df_mabx_bridge.link import LinkConfig, ReceiveLink
from bench_fuzz import FuzzConfig, fuzz_receive_path
from timing import write_result

GOALS = {"lockstep_cycles_per_s": 1000, "fuzz_crashes": 0}


@dataclass
class BenchConfig:
    """What to measure."""

    cycles: int = 10_000
    """Lockstep cycles through the bridge (and again over UDP alone)."""
    datagrams: int = 1_000_000
    """Datagrams through the fuzzed receive path."""
    seed: int = 0
    """Seed of the fuzz datagrams."""
    deadline_s: float = 1.0
    """The virtual MABX's lockstep deadline: a cycle that waited this long for its command is a lost one."""
    engine_params: str = ""
    """Virtual engine parameter file; empty: the parameters shipped with h2df_plant."""


def start_virtual_mabx(port: int, config: BenchConfig) -> subprocess.Popen:
    """The virtual MABX as a plain command: lockstep, ``config.cycles`` cycles, then it exits."""
    return subprocess.Popen([sys.executable, "-m", "h2df_mabx_bridge.virtual_mabx", "--port", str(port),
                             "--clock", "lockstep", "--cycles", str(config.cycles),
                             "--deadline-s", str(config.deadline_s), "--engine-params", config.engine_params,
                             "--status-period-s", "3600"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def final_status(process: subprocess.Popen, timeout_s: float = 30.0) -> dict[str, str]:
    """The last status line of a finished plain virtual MABX, as key -> value."""
    output, _ = process.communicate(timeout=timeout_s)
    lines = [line for line in output.splitlines() if line.startswith("clock=")]
    if process.returncode != 0 or not lines:
        raise RuntimeError(f"virtual MABX failed (exit {process.returncode}):\n{output}")
    return dict(pair.split("=", 1) for pair in lines[-1].split())


def command_for(report_cycle: int, timestamp_us: int) -> ActuationCommand:
    """The base calibration for the cycle after ``report_cycle``, as the host would send it."""
    return ActuationCommand(cycle=report_cycle + 1, timestamp_us=timestamp_us, answers_cycle=report_cycle,
                            **dict(zip(signals.ACTUATOR_FIELDS, signals.BASE_CALIBRATION.tolist())),
                            mode=Mode.RL_ACTIVE)


def lockstep_udp_only(config: BenchConfig) -> dict:
    """Cycles per second of the virtual MABX answered directly over UDP (no ROS)."""
    port = free_udp_port()
    mabx = start_virtual_mabx(port, config)
    start_s = time.monotonic()
    link = ReceiveLink(CycleReport, Role.MABX, LinkConfig(timeout_s=30.0, deadline_s=1.0), 0.0)
    times = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as host:
        host.bind(("127.0.0.1", 0))
        host.settimeout(0.2)
        with tqdm(total=config.cycles, desc="lockstep over UDP", unit="cycle", disable=None) as progress:
            while len(times) < config.cycles and mabx.poll() is None:
                # A heartbeat tells the MABX where the host is; it starts cycling when it hears one.
                host.sendto(encode(Heartbeat(cycle=0, timestamp_us=0, role=Role.HOST)), ("127.0.0.1", port))
                while len(times) < config.cycles:
                    try:
                        datagram, _ = host.recvfrom(2048)
                    except TimeoutError:
                        break
                    now = time.monotonic() - start_s
                    report = link.receive(datagram, now)
                    if isinstance(report, CycleReport):
                        host.sendto(encode(command_for(report.cycle, int(now * 1e6))), ("127.0.0.1", port))
                        times.append(now)
                        progress.update()
    status = final_status(mabx)
    return {"cycles": len(times), "seconds": times[-1] - times[0],
            "cycles_per_s": (len(times) - 1) / (times[-1] - times[0]),
            "fallback_cycles": int(status["fallback_cycles"]), "gaps": link.counters.gaps}


def lockstep_through_bridge(config: BenchConfig, log_dir: pathlib.Path) -> dict:
    """Cycles per second of the closed loop virtual MABX -> bridge -> this ROS node -> bridge -> virtual MABX."""
    port = free_udp_port()
    rclpy.init()
    node = rclpy.create_node("bench_mabx_host")
    actuations = create_publisher(node, Actuation, ACTUATION_TOPIC, CYCLE_QOS)
    received: list[tuple[int, float, int]] = []
    bridge_status: dict[str, str] = {}
    base = dict(zip(signals.ACTUATOR_FIELDS, signals.BASE_CALIBRATION.tolist()))

    def on_cycle(cycle: EngineCycle) -> None:
        actuations.publish(Actuation(cycle=cycle.cycle + 1, answers_cycle=cycle.cycle, **base))
        received.append((cycle.cycle, time.monotonic(), cycle.status_flags))

    def on_diagnostics(array: DiagnosticArray) -> None:
        if array.status[0].name == bridge_node.DIAGNOSTIC_NAME:
            bridge_status.update(values_of(array))

    cycles = create_subscription(node, EngineCycle, ENGINE_CYCLE_TOPIC, on_cycle, CYCLE_QOS)
    create_subscription(node, DiagnosticArray, DIAGNOSTICS_TOPIC, on_diagnostics, 10)
    prepare_to_spin(node)   # spun as the graph's nodes are: spin_once() returns at least every WAKE_S
    executor = LeanExecutor()
    executor.add_node(node)
    try:
        with ros_run("h2df_mabx_bridge", "bridge_node", {"mabx_port": port, "local_port": 0, "timeout_s": 5.0},
                     log_dir=log_dir):
            deadline = time.monotonic() + 60.0
            while not (cycles.get_publisher_count() and actuations.get_subscription_count()):
                executor.spin_once()
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the bridge did not come up; see {log_dir / 'bridge_node.log'}")
            mabx = start_virtual_mabx(port, config)
            try:
                with tqdm(total=config.cycles, desc="lockstep through the bridge", unit="cycle",
                          disable=None) as progress:
                    while len(received) < config.cycles and mabx.poll() is None:
                        executor.spin_once()
                        progress.update(len(received) - progress.n)
                status = final_status(mabx)
            finally:
                stop(mabx)
            settle = time.monotonic() + 2.5  # one more bridge diagnostics message with the final counters
            while time.monotonic() < settle:
                executor.spin_once()
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    numbers = [c for c, _, _ in received]
    times = [t for _, t, _ in received]
    not_applied = sum(1 for _, _, flags in received[1:] if not flags & EngineCycle.STATUS_RL_ACTIVE)
    return {"cycles": len(received), "seconds": times[-1] - times[0],
            "cycles_per_s": (len(received) - 1) / (times[-1] - times[0]),
            "contiguous": numbers == list(range(numbers[0], numbers[0] + len(numbers))),
            "cycles_without_host_command": not_applied, "mabx_fallback_cycles": int(status["fallback_cycles"]),
            "bridge_counters": {k: int(v) for k, v in bridge_status.items() if v.lstrip("-").isdigit()}}


def lockstep_goal_met(bridge: dict) -> bool:
    """Whether a :func:`lockstep_through_bridge` run met the goal: the rate, every cycle in order, each commanded."""
    return bool(bridge["cycles_per_s"] >= GOALS["lockstep_cycles_per_s"] and bridge["contiguous"]
                and bridge["cycles_without_host_command"] == 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1,000 cycles and 50,000 datagrams")
    parser.add_argument("--engine-params", default="", metavar="PARAMS.json",
                        help="virtual engine parameters (default: those shipped with h2df_plant)")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json", help="write the results here")
    args = parser.parse_args()
    size = {"cycles": 1000, "datagrams": 50_000} if args.quick else {}
    config = BenchConfig(**size, engine_params=args.engine_params)
    log_dir = (args.json.parent if args.json else pathlib.Path("/tmp")) / "bench_mabx_logs"
    log_dir.mkdir(parents=True, exist_ok=True)

    result = {"config": asdict(config), "goals": GOALS, "cpus": os.cpu_count(),
              "load_average_at_start": os.getloadavg(),
              "machine": platform.processor() or platform.machine(), "python": platform.python_version()}
    result["lockstep_through_bridge"] = lockstep_through_bridge(config, log_dir)
    result["lockstep_udp_only"] = lockstep_udp_only(config)
    result["fuzz"] = fuzz_receive_path(FuzzConfig(inputs=config.datagrams, seed=config.seed))
    bridge, fuzz = result["lockstep_through_bridge"], result["fuzz"]
    result["goals_met"] = {
        "lockstep_cycles_per_s": lockstep_goal_met(bridge),
        "fuzz_crashes": fuzz["crashes"] == 0 and fuzz["misfiled"] == 0 and fuzz["every_input_counted"]}
    print(json.dumps({k: result[k] for k in ("lockstep_through_bridge", "lockstep_udp_only", "fuzz", "goals_met")},
                     indent=2))
    write_result(result, args.json)


if __name__ == "__main__":
    main()
