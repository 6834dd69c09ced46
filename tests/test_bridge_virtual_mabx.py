"""The virtual MABX over UDP, alone and as a plain command; then bridge and virtual MABX as ROS processes, closed loop.

Everything binds 127.0.0.1 on free ports. The closed-loop runs are in
lockstep: this test answers every EngineCycle k with an Actuation for k+1,
as the selector would, and checks what came through against what the virtual
MABX says it injected.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from h2df_bringup.processes import EPHEMERAL_PORTS
from h2df_msgs.msg import Actuation, EngineCycle, LoadReference
from h2df_common import signals
from h2df_common.diagnostics import values_of
from h2df_common.graph import ACTUATION_TOPIC, CYCLE_QOS, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC
from rclpy.duration import Duration

from h2df_mabx_bridge import bridge_node, virtual_mabx
from h2df_mabx_bridge.codec import ActuationCommand, CycleReport, Heartbeat, Mode, Role, encode
from h2df_mabx_bridge.link import LinkConfig, ReceiveLink
from h2df_mabx_bridge.mabx_server import VirtualMabx, VirtualMabxConfig
from ros_processes import LatePublisher, free_udp_port, ros_run, wait_until

COMMANDED = np.array([0.40, 1100.0, -1.0, 3.0])
"""What the host commands in these tests: inside the bounds, different from the base calibration."""


def command(cycle: int, actuation: np.ndarray = COMMANDED, mode: Mode = Mode.RL_ACTIVE) -> bytes:
    return encode(ActuationCommand(cycle=cycle, timestamp_us=int(time.monotonic() * 1e6), answers_cycle=cycle - 1,
                                   **dict(zip(signals.ACTUATOR_FIELDS, actuation.tolist())), mode=mode))


def applied(report: CycleReport) -> np.ndarray:
    return np.array([getattr(report, name) for name in signals.ACTUATOR_FIELDS])


class Host:
    """A UDP host on a free port with its own receive link, talking to one MABX address."""

    def __init__(self, mabx: tuple[str, int]) -> None:
        self.mabx = mabx
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind(("127.0.0.1", 0))
        self.socket.settimeout(0.1)
        self.link = ReceiveLink(CycleReport, Role.MABX, LinkConfig(timeout_s=30.0, deadline_s=30.0), time.monotonic())

    def send(self, datagram: bytes) -> None:
        self.socket.sendto(datagram, self.mabx)

    def hello(self, timeout_s: float = 30.0) -> CycleReport:
        """Send heartbeats until the MABX answers with its first cycle report (it starts once it knows the host)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.send(encode(Heartbeat(cycle=0, timestamp_us=0, role=Role.HOST)))
            try:
                return self.next_report(timeout_s=0.3)
            except AssertionError:
                continue
        raise AssertionError("the virtual MABX never started")

    def next_report(self, timeout_s: float = 10.0) -> CycleReport:
        """The next fresh cycle report."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                datagram, _ = self.socket.recvfrom(2048)
            except TimeoutError:
                continue
            message = self.link.receive(datagram, time.monotonic())
            if isinstance(message, CycleReport):
                return message
        raise AssertionError("no cycle report from the virtual MABX")

    def close(self) -> None:
        self.socket.close()


@pytest.fixture
def serve():
    """Start a virtual MABX on a free port in a thread: ``serve(**options) -> (server, host, first report)``."""
    running = []

    def start(**options) -> tuple[VirtualMabx, Host, CycleReport]:
        server = VirtualMabx(VirtualMabxConfig.from_options({"port": 0, "clock": "lockstep", **options}))
        stop = threading.Event()
        thread = threading.Thread(target=server.serve, args=(stop, False), daemon=True)
        thread.start()
        host = Host(server.address)
        running.append((stop, thread, host))
        return server, host, host.hello()

    yield start
    for stop, thread, host in running:
        stop.set()
        thread.join(5)
        host.close()


# -- the virtual MABX alone, over UDP ----------------------------------------------------------------------------

def test_lockstep_applies_each_command_for_its_cycle(serve):
    server, host, first = serve()
    assert first.cycle == 0 and first.status_flags == EngineCycle.STATUS_FALLBACK_APPLIED
    np.testing.assert_allclose(applied(first), signals.BASE_CALIBRATION)
    for k in range(1, 30):
        host.send(command(k))
        report = host.next_report()
        assert report.cycle == k and report.status_flags == EngineCycle.STATUS_RL_ACTIVE
        np.testing.assert_allclose(applied(report), COMMANDED)
        assert report.engine_speed_rpm == signals.ENGINE_SPEED_RPM
        assert 0.0 < report.h2_energy_share_pct < 100.0 and math.isfinite(report.ca50_deg)
    assert server.status()["commands_applied"] == 29 and server.status()["fallback_cycles"] == 1


@pytest.mark.parametrize("send, why", [
    (lambda host, k: None, "no command"),
    (lambda host, k: host.send(command(k, np.full(4, math.nan), Mode.REQUEST_FALLBACK)), "fallback requested"),
    (lambda host, k: host.send(command(k + 5)), "a command for another cycle"),
])
def test_without_a_command_for_the_cycle_it_runs_the_base_calibration_at_the_deadline(serve, send, why):
    server, host, _ = serve(deadline_s=0.2)
    send(host, 1)
    report = host.next_report()
    assert report.cycle == 1 and report.status_flags == EngineCycle.STATUS_FALLBACK_APPLIED, why
    np.testing.assert_allclose(applied(report), signals.BASE_CALIBRATION)


def test_an_actuation_beyond_the_bounds_is_clipped_and_flagged(serve):
    server, host, _ = serve()
    host.send(command(1, signals.ACTUATOR_UPPER + 1.0))
    report = host.next_report()
    np.testing.assert_allclose(applied(report), signals.ACTUATOR_UPPER)
    assert report.status_flags == EngineCycle.STATUS_RL_ACTIVE | EngineCycle.STATUS_ACTUATOR_SATURATED
    assert server.status()["saturated_cycles"] == 1


def test_a_command_after_its_cycle_ran_is_too_late_and_changes_nothing(serve):
    server, host, _ = serve(deadline_s=0.1)
    assert host.next_report().cycle == 1  # ran on the base calibration at the deadline
    host.send(command(1))
    host.send(command(2))
    report = host.next_report()
    assert report.cycle == 2 and report.status_flags == EngineCycle.STATUS_RL_ACTIVE
    assert server.status()["commands_too_late"] == 1


def test_garbage_from_the_host_is_counted_and_the_loop_goes_on(serve):
    server, host, _ = serve()
    for datagram in (b"", b"\x00" * 69, command(1)[:-1], command(1)[:30] + b"x" + command(1)[31:]):
        host.send(datagram)
    host.send(command(1))
    assert host.next_report().status_flags == EngineCycle.STATUS_RL_ACTIVE
    assert server.status()["from_host_rejected"] == 4


def test_the_bench_load_request_goes_with_every_report(serve):
    _, _, report = serve(load_request_bar=7.5)
    assert report.load_request_valid == 1 and report.load_request_imep_bar == 7.5


def test_realtime_never_runs_a_cycle_before_its_time(serve):
    _, host, report = serve(clock="realtime")
    stamps = [report.timestamp_us * 1e-6]
    for k in range(1, 6):
        host.send(command(k))
        report = host.next_report()
        assert report.cycle == k and report.status_flags & EngineCycle.STATUS_RL_ACTIVE
        stamps.append(report.timestamp_us * 1e-6)
    assert all(t - stamps[0] >= k * signals.CYCLE_TIME_S - 1e-6 for k, t in enumerate(stamps))


# -- the plain command -------------------------------------------------------------------------------------------

@pytest.mark.graph
def test_the_plain_command_serves_its_cycles_and_exits():
    port = free_udp_port()
    process = subprocess.Popen([sys.executable, "-m", "h2df_mabx_bridge.virtual_mabx", "--port", str(port),
                                "--clock", "lockstep", "--cycles", "20", "--deadline-s", "5.0"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    host = Host(("127.0.0.1", port))
    try:
        assert host.hello().cycle == 0
        for k in range(1, 20):
            host.send(command(k))
            assert host.next_report().cycle == k
        output, _ = process.communicate(timeout=30)
    finally:
        process.kill()
        host.close()
    assert process.returncode == 0, output
    assert f"virtual MABX on 127.0.0.1:{port}, clock lockstep" in output
    assert "cycles=20 commands_applied=19 fallback_cycles=1" in output


@pytest.mark.graph
@pytest.mark.parametrize("options, message", [
    (["--clock", "sometimes"], "clock='sometimes'; use one of realtime, lockstep"),
    (["--drop-fraction", "0.7", "--corrupt-fraction", "0.7"], "fault fractions add up to 1.400"),
])
def test_the_plain_command_refuses_bad_options(options, message):
    result = subprocess.run([sys.executable, "-m", "h2df_mabx_bridge.virtual_mabx", "--port", "0", *options],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and message in result.stderr


# -- bridge and virtual MABX as ROS processes, closed loop ----------------------------------------------------------

@pytest.mark.graph
@pytest.mark.parametrize("parameters, message", [
    ({"mabx_address": "mabx.local"}, "mabx_address='mabx.local': must be an IPv4 address"),
    ({"mabx_port": 0}, "parameter mabx_port=0 must be in [1, 65535]"),
    ({"timeout_s": 0.0}, "parameter timeout_s=0.0 must be finite and >= 0.001"),
])
def test_the_bridge_refuses_bad_parameters_before_it_starts(tmp_path, parameters, message):
    with ros_run("h2df_mabx_bridge", "bridge_node", {"local_port": 0, **parameters}, log_dir=tmp_path) as process:
        assert process.wait(30) == 2
    assert message in (tmp_path / "bridge_node.log").read_text()


CLEAN_CYCLES = 300
FAULT_CYCLES = 150
FAULT_WINDOW = {"faults_from_cycle": 40, "faults_until_cycle": 130}
"""Faults only once the loop runs (after discovery) and not at the end, so that every one is seen."""


class ClosedLoop:
    """This test as the rest of the graph: answers every EngineCycle, records cycles, references, diagnostics."""

    def __init__(self) -> None:
        rclpy.init()
        self.node = rclpy.create_node("test_mabx_host")
        self.cycles: list[EngineCycle] = []
        self.references: list[LoadReference] = []
        self.diagnostics: dict[str, tuple[float, dict[str, str]]] = {}
        """Latest status by name: (when it arrived, its values)."""
        self.bridge_history: list[tuple[bytes, str, int]] = []
        """Every bridge status: (level, message, engine cycles received by then)."""
        self.answer_delays_s: dict[int, float] = {}
        """How long the answer to a cycle waits (cycle -> s; none for a cycle not named)."""
        self.answers = LatePublisher(self.node.create_publisher(Actuation, ACTUATION_TOPIC, CYCLE_QOS))
        self.node.create_subscription(EngineCycle, ENGINE_CYCLE_TOPIC, self._on_cycle, CYCLE_QOS)
        self.node.create_subscription(LoadReference, REFERENCE_TOPIC, self.references.append, CYCLE_QOS)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, 50)

    def _on_cycle(self, cycle: EngineCycle) -> None:
        self.cycles.append(cycle)
        answer = Actuation(cycle=cycle.cycle + 1, answers_cycle=cycle.cycle,
                           **dict(zip(signals.ACTUATOR_FIELDS, COMMANDED.tolist())))
        self.answers.publish(answer, self.answer_delays_s.get(cycle.cycle, 0.0))

    def _on_diagnostics(self, array: DiagnosticArray) -> None:
        status = array.status[0]
        self.diagnostics[status.name] = (time.monotonic(), values_of(array))
        if status.name == bridge_node.DIAGNOSTIC_NAME:
            self.bridge_history.append((status.level, status.message, len(self.cycles)))

    def spin(self) -> None:
        self.answers.spin(self.node)

    def status(self, name: str) -> dict[str, str]:
        return self.diagnostics.get(name, (0.0, {}))[1]

    def run(self, mabx_options: dict, bridge_options: dict, log_dir, on_running=None) -> tuple[dict, dict]:
        """Virtual MABX and bridge until the MABX has run its cycles; the final (MABX, bridge) diagnostics."""
        mabx_port = free_udp_port()
        logs = f"see {log_dir}/virtual_mabx.log and {log_dir}/bridge_node.log"
        with ros_run("h2df_mabx_bridge", "virtual_mabx", {"port": mabx_port, "clock": "lockstep",
                                                          "idle_when_finished": True, **mabx_options}, log_dir) as mabx:
            # The MABX is up (it idles until a host speaks) before the bridge starts counting its silence.
            assert wait_until(lambda: virtual_mabx.DIAGNOSTIC_NAME in self.diagnostics, 60.0, self.spin), logs
            with ros_run("h2df_mabx_bridge", "bridge_node", {"mabx_port": mabx_port, **bridge_options},
                         log_dir) as bridge:
                self._until_done(mabx, bridge, logs, on_running)
        return self.status(virtual_mabx.DIAGNOSTIC_NAME), self.status(bridge_node.DIAGNOSTIC_NAME)

    def _until_done(self, mabx, bridge, logs: str, on_running) -> None:
        """Spin until the MABX ran its cycles and the bridge published its counters after that."""
        assert wait_until(lambda: len(self.cycles) > 0, 60.0, self.spin), logs
        if on_running is not None:
            on_running()
        assert wait_until(lambda: self.status(virtual_mabx.DIAGNOSTIC_NAME).get("finished") == "True",
                          120.0, self.spin), logs
        finished_at = time.monotonic()
        assert wait_until(lambda: self.diagnostics.get(bridge_node.DIAGNOSTIC_NAME, (0.0,))[0] > finished_at,
                          10.0, self.spin), logs
        assert mabx.poll() is None and bridge.poll() is None, logs

    def numbers(self) -> list[int]:
        return [c.cycle for c in self.cycles]

    def missing(self) -> int:
        """Cycles between the first and the last one received that never arrived."""
        numbers = self.numbers()
        return numbers[-1] - numbers[0] + 1 - len(numbers)

    def close(self) -> None:
        self.node.destroy_node()
        rclpy.try_shutdown()


@pytest.fixture
def loop():
    closed_loop = ClosedLoop()
    yield closed_loop
    closed_loop.close()


def counters(status: dict[str, str]) -> dict[str, int]:
    return {k: int(v) for k, v in status.items() if v.lstrip("-").isdigit()}


@pytest.mark.graph
def test_closed_loop_in_lockstep_forwards_every_cycle_once_in_order(loop, tmp_path):
    bridge_port = free_udp_port()

    def send_garbage():  # to the bridge, from this process: counted, never forwarded, the loop goes on
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            for datagram in [b"", b"hello", b"H2MX" + bytes(129), encode(Heartbeat(cycle=0, timestamp_us=0,
                                                                                    role=Role.HOST))] * 5:
                sender.sendto(datagram, ("127.0.0.1", bridge_port))

    mabx, bridge = loop.run({"cycles": CLEAN_CYCLES, "deadline_s": 0.3, "load_request_bar": 7.5},
                            {"local_port": bridge_port, "deadline_s": 0.25}, tmp_path, on_running=send_garbage)
    mabx, bridge = counters(mabx), counters(bridge)
    # The bridge holds its first heartbeat, which starts the MABX, until this test subscribes: no cycle is lost.
    assert loop.numbers() == list(range(CLEAN_CYCLES))
    # Once discovery is done our commands reach the MABX, and from then on every cycle applies them.
    first_applied = next(i for i, c in enumerate(loop.cycles) if c.status_flags & EngineCycle.STATUS_RL_ACTIVE)
    answered = loop.cycles[first_applied:]
    assert answered[0].cycle < 40
    not_applied = [(c.cycle, c.status_flags, c.safety_stop_flags) for c in answered
                   if c.status_flags != EngineCycle.STATUS_RL_ACTIVE]
    assert not_applied == [], f"cycles not applied (cycle, status, safety) from cycle {answered[0].cycle}: " \
                              f"{not_applied}; MABX {mabx}"
    for cycle in answered:
        np.testing.assert_allclose([getattr(cycle, f) for f in signals.ACTUATOR_FIELDS], COMMANDED)
        assert cycle.source == EngineCycle.SOURCE_MABX and cycle.header.frame_id == bridge_node.FRAME_ID
        assert cycle.load_request_valid and cycle.load_request_imep_bar == 7.5
    assert {(r.cycle, r.origin, r.imep_ref_bar) for r in loop.references} >= {
        (c.cycle + 1, LoadReference.ORIGIN_BENCH, 7.5) for c in answered}
    assert bridge["accepted"] == CLEAN_CYCLES and bridge["newest_cycle"] == CLEAN_CYCLES - 1
    assert bridge["rejected"] == 20 and bridge["bad_length"] == 10 and bridge["bad_version"] == 5
    assert bridge["unexpected"] == 5
    assert (bridge["gaps"], bridge["duplicates"], bridge["reorders"], bridge["late"], bridge["timeouts"]) == (0,) * 5
    assert mabx["cycles"] == CLEAN_CYCLES and mabx["from_host_rejected"] == 0


FAULTS = {
    # option set -> (injected counter, the bridge counters that must equal it, cycles missing per fault)
    "drop": ({"drop_fraction": 0.05}, "injected_dropped", ("gaps",), 1),
    "duplicate": ({"duplicate_fraction": 0.05}, "injected_duplicated", ("duplicates",), 0),
    "reorder": ({"reorder_fraction": 0.05}, "injected_reordered", ("reorders", "gaps"), 1),
    # delayed past the bridge's deadline (0.25 s), not past the MABX's, so that no later cycle overtakes it
    "delay": ({"delay_fraction": 0.04, "delay_s": 0.5, "deadline_s": 0.8}, "injected_delayed", ("late",), 1),
    "corrupt": ({"corrupt_fraction": 0.05}, "injected_corrupted", ("rejected", "gaps"), 1),
}


@pytest.mark.graph
@pytest.mark.parametrize("fault", FAULTS)
def test_each_injected_fault_is_counted_by_the_bridge_and_never_forwarded_as_fresh(loop, tmp_path, fault):
    options, injected, bridge_counters, missing_per_fault = FAULTS[fault]
    mabx, bridge = loop.run({"cycles": FAULT_CYCLES, "deadline_s": 0.2, "seed": 1, **FAULT_WINDOW, **options},
                            {"local_port": 0, "deadline_s": 0.25}, tmp_path)
    mabx, bridge = counters(mabx), counters(bridge)
    assert mabx[injected] > 0, "the seed injected nothing; choose another"
    for name in bridge_counters:
        assert bridge[name] == mabx[injected], name
    numbers = loop.numbers()
    assert numbers == sorted(set(numbers)) and numbers[-1] == FAULT_CYCLES - 1
    assert loop.missing() == missing_per_fault * mabx[injected]
    quiet = {"gaps", "duplicates", "reorders", "late", "rejected", "timeouts"} - set(bridge_counters)
    assert {name: bridge[name] for name in quiet} == dict.fromkeys(quiet, 0)


@pytest.mark.graph
def test_a_silent_mabx_is_a_fault_announced_and_nothing_stale_is_forwarded(loop, tmp_path):
    mabx, bridge = loop.run({"cycles": FAULT_CYCLES, "deadline_s": 0.3, "silence_at_cycle": 60,
                             "silence_cycles": 8}, {"local_port": 0, "deadline_s": 0.25, "timeout_s": 1.0},
                            tmp_path)
    mabx, bridge = counters(mabx), counters(bridge)
    assert mabx["injected_silenced"] == 8 and bridge["timeouts"] == 1 and bridge["gaps"] == 8
    numbers = loop.numbers()
    assert numbers == sorted(set(numbers)) and not set(range(60, 68)) & set(numbers)
    errors = [(message, seen) for level, message, seen in loop.bridge_history if level == DiagnosticStatus.ERROR]
    assert errors and all("silent" in message for message, _ in errors)
    assert all(loop.cycles[seen - 1].cycle == 59 for _, seen in errors)  # nothing forwarded while silent


@pytest.mark.graph
def test_a_bridge_that_forwarded_its_cycles_sends_the_answer_to_the_last_before_it_exits(loop, tmp_path):
    # Else the answer never reaches the MABX, and its writer (the selector) waits, to stop, for a reader that is gone.
    cycles, mabx_port = 40, free_udp_port()
    loop.answer_delays_s[cycles - 1] = 0.02   # well inside the engine cycle the bridge waits for it
    logs = f"see {tmp_path}/virtual_mabx.log and {tmp_path}/bridge_node.log"
    with ros_run("h2df_mabx_bridge", "virtual_mabx", {"port": mabx_port, "clock": "lockstep", "cycles": 2 * cycles,
                                                      "deadline_s": 0.3, "idle_when_finished": True}, tmp_path):
        assert wait_until(lambda: virtual_mabx.DIAGNOSTIC_NAME in loop.diagnostics, 60.0, loop.spin), logs
        with ros_run("h2df_mabx_bridge", "bridge_node", {"mabx_port": mabx_port, "n_cycles": cycles},
                     tmp_path) as bridge:
            assert wait_until(lambda: bridge.poll() is not None, 60.0, loop.spin), logs
        assert bridge.returncode == 0, logs
        assert loop.answers.publisher.wait_for_all_acked(Duration(seconds=0.5))
        assert wait_until(lambda: counters(loop.status(bridge_node.DIAGNOSTIC_NAME)).get("commands_sent") == cycles,
                          2.0, loop.spin), loop.status(bridge_node.DIAGNOSTIC_NAME)
    assert loop.numbers() == list(range(cycles))


@pytest.mark.skipif(not EPHEMERAL_PORTS.exists(), reason="the system's own port range is known on Linux only")
def test_a_port_chosen_for_a_node_lies_above_the_range_the_system_hands_out_and_is_free():
    # a port the system hands out may go to another socket (a DDS participant starting) before the node binds it
    highest_ephemeral = int(EPHEMERAL_PORTS.read_text().split()[1])
    ports = {free_udp_port() for _ in range(20)}
    assert all(highest_ephemeral < port <= 65535 for port in ports) and len(ports) > 1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as node:
        node.bind(("127.0.0.1", ports.pop()))   # free: the node it is meant for can bind it
