"""The bridge's core without ROS: heartbeats and health reports on schedule (on a clock the test moves), the link
state's changes reported at once, the actuation on the wire, and the loop serving the virtual MABX over UDP."""

from __future__ import annotations

import math
import socket
import threading

import numpy as np
import pytest
from h2df_common import signals
from h2df_common.diagnostics import ERROR, OK, WARN

from h2df_mabx_bridge.bridge_core import DIAGNOSTICS_PERIOD_S, BridgeConfig, BridgeCore
from h2df_mabx_bridge.codec import ActuationCommand, CodecError, CycleReport, Heartbeat, Mode, Role, decode, encode
from h2df_mabx_bridge.mabx_server import VirtualMabx, VirtualMabxConfig
from ros_processes import wait_until


class Clock:
    """A clock the test moves, in seconds."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def receiver():
    """A UDP socket standing in for the MABX: what the bridge sends lands here."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    yield sock
    sock.close()


def report(cycle: int, timestamp_us: int) -> bytes:
    values = dict(zip(signals.OUTPUT_FIELDS, (6.5, 500.0, 0.3, 4.0)))
    values.update(zip(signals.ACTUATOR_FIELDS, signals.BASE_CALIBRATION.tolist()))
    return encode(CycleReport(cycle=cycle, timestamp_us=timestamp_us, **values, engine_speed_rpm=1500.0,
                              h2_energy_share_pct=math.nan, ca50_deg=math.nan, load_request_imep_bar=math.nan,
                              status_flags=0, safety_stop_flags=0, load_request_valid=0))


def test_heartbeats_and_health_reports_come_on_schedule_and_a_silence_is_reported_at_once():
    clock = Clock()
    core = BridgeCore(BridgeConfig(local_port=0, timeout_s=1.0, heartbeat_period_s=0.5), clock)
    try:
        heartbeats, reports = [], []
        for step in range(57):                  # 3.5 s in steps of 1/16 s; the MABX talks once, at 0.5 s
            if step == 8:
                assert core.receive(report(0, 500_000), step / 16) is not None
            due = core.due(step / 16)
            if due.heartbeat is not None:
                heartbeats.append(decode(due.heartbeat))
            if due.health is not None:
                reports.append((step / 16, due.health.level, due.changed))
        assert len(heartbeats) == 8                                              # at 0, 0.5, ... 3.5 s
        assert all(isinstance(h, Heartbeat) and h.role == Role.HOST for h in heartbeats)
        # at 0 and every second; at once when the timeout passed after it talked, and every second from then
        assert reports == [(0.0, OK, False), (1.0, OK, False), (1.5625, ERROR, True), (2.5625, ERROR, False)]
    finally:
        core.close()


def test_a_mabx_not_heard_yet_is_awaited_not_silent():
    core = BridgeCore(BridgeConfig(local_port=0, timeout_s=1.0), Clock())
    try:
        reports = [core.due(step / 16) for step in range(57)]              # 3.5 s; the MABX never talks
        health = [due.health for due in reports if due.health is not None]
        assert [h.level for h in health] == [OK, OK, WARN, WARN]                 # overdue, but no fault
        assert not any(due.changed for due in reports)                           # nothing for the log
        assert all(h.values["state"] == "waiting" and h.values["timeouts"] == 0 for h in health)
        assert "no datagram from the MABX" in health[-1].message
        assert core.receive(report(0, 3_600_000), 3.6) is not None                 # it starts late: no timeout
        assert core.health(3.7).level == OK and core.link.counters.timeouts == 0
    finally:
        core.close()


def test_a_mabx_that_talks_again_is_reported_at_once_and_only_fresh_reports_pass():
    clock = Clock()
    core = BridgeCore(BridgeConfig(local_port=0, timeout_s=1.0), clock)
    try:
        core.due(0.0)
        assert core.receive(report(4, 100_000), 0.1) is not None
        assert core.due(1.5).health.level == ERROR
        assert core.receive(report(7, 1_500_000), 1.5) is not None
        assert core.receive(report(7, 1_500_000), 1.5) is None                  # a duplicate
        assert core.receive(report(6, 1_500_000), 1.5) is None                  # reordered
        assert core.receive(b"H2MX garbage", 1.5) is None
        due = core.due(1.6)
        assert due.changed and due.health.level == OK and due.health.message.startswith("cycle 7, 2 forwarded")
        values = due.health.values
        assert (values["state"], values["duplicates"], values["reorders"], values["rejected"]) == ("ok", 1, 1, 1)
        assert values["timeouts"] == 1
        assert core.due(2.0).health is None                                     # the next one a second later
        assert core.due(1.6 + DIAGNOSTICS_PERIOD_S).health is not None
    finally:
        core.close()


def test_the_actuation_goes_out_as_a_command_and_non_finite_values_ask_for_the_fallback(receiver):
    core = BridgeCore(BridgeConfig(mabx_port=receiver.getsockname()[1], local_port=0))
    try:
        commanded = [0.40, 1100.0, -1.0, 3.0]
        core.send_actuation(5, 4, commanded)
        core.send_actuation(6, 5, [0.40, math.nan, -1.0, 3.0])
        first, second = (decode(receiver.recvfrom(2048)[0]) for _ in range(2))
        assert isinstance(first, ActuationCommand) and (first.cycle, first.answers_cycle, first.mode) == (
            5, 4, Mode.RL_ACTIVE)
        assert np.allclose([getattr(first, f) for f in signals.ACTUATOR_FIELDS], commanded)
        assert second.mode == Mode.REQUEST_FALLBACK
        assert all(math.isnan(getattr(second, f)) for f in signals.ACTUATOR_FIELDS)
        with pytest.raises(CodecError):
            core.send_actuation(2 ** 64, 5, commanded)                          # no such cycle in the protocol
        assert (core.sent["commands_sent"], core.sent["send_errors"]) == (2, 1)
    finally:
        core.close()


def test_the_loop_serves_the_virtual_mabx_in_lockstep_every_cycle_answered():
    cycles = 40
    server = VirtualMabx(VirtualMabxConfig(port=0, clock="lockstep", deadline_s=5.0, cycles=cycles))
    core = BridgeCore(BridgeConfig(mabx_port=server.address[1], local_port=0, timeout_s=30.0, deadline_s=5.0))
    received, healths = [], []

    def answer(cycle_report: CycleReport) -> None:      # a host that holds the applied actuation
        received.append(cycle_report.cycle)
        core.send_actuation(cycle_report.cycle + 1, cycle_report.cycle,
                            [getattr(cycle_report, f) for f in signals.ACTUATOR_FIELDS])

    stop_server, stop_bridge = threading.Event(), threading.Event()
    threads = [threading.Thread(target=server.serve, args=(stop_server,)),
               threading.Thread(target=core.serve, args=(stop_bridge, answer, lambda *health: healths.append(health)))]
    for thread in threads:
        thread.start()
    try:
        assert wait_until(lambda: server.finished, 60.0)
        assert wait_until(lambda: len(received) == cycles, 10.0)
    finally:
        stop_server.set()
        stop_bridge.set()
        for thread in threads:
            thread.join()
    assert received == list(range(cycles))
    assert server.counters.commands_applied == cycles - 1 and server.counters.fallback_cycles == 1   # cycle 0
    assert core.sent["commands_sent"] == cycles and core.sent["heartbeats_sent"] >= 1
    assert healths and all(health.level == OK for health, _ in healths)


def test_no_report_is_passed_on_after_the_one_that_stopped_the_loop(receiver):
    # three reports waiting at once: the host stops at the first (its last cycle), the others stay unread
    core = BridgeCore(BridgeConfig(mabx_port=receiver.getsockname()[1], local_port=0, timeout_s=30.0, deadline_s=5.0),
                      Clock())
    for cycle in range(3):
        receiver.sendto(report(cycle, 1000 * cycle), core.address)
    passed, stop = [], threading.Event()

    def last_cycle(cycle_report: CycleReport) -> None:
        passed.append(cycle_report.cycle)
        stop.set()

    core.serve(stop, last_cycle, lambda *health: None)
    assert passed == [0]


@pytest.mark.parametrize(("settings", "message"), [
    ({"mabx_address": "mabx.local"}, "mabx_address='mabx.local': must be an IPv4 address"),
    ({"mabx_port": 0}, "mabx_port=0: must be a UDP port"),
    ({"heartbeat_period_s": 0.0}, "heartbeat_period_s=0.0: must be above 0 s"),
    ({"timeout_s": -1.0}, "timeout_s=-1.0: must be above 0 s"),
])
def test_a_bad_setting_is_refused_saying_which(settings, message):
    with pytest.raises(ValueError, match=message):
        BridgeConfig(**settings)
