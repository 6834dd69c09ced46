"""The shared receive path: only fresh cycles pass, and every datagram is counted exactly once where it belongs."""

from __future__ import annotations

import dataclasses
import math

import pytest
from h2df_common import signals
from hypothesis import given
from hypothesis import strategies as st

from h2df_mabx_bridge.codec import ActuationCommand, CycleReport, Heartbeat, Mode, Role, encode
from h2df_mabx_bridge.link import SEEN_WINDOW, LinkConfig, LinkState, ReceiveLink

CONFIG = LinkConfig(timeout_s=1.0, deadline_s=0.04)
CYCLE_S = signals.CYCLE_TIME_S
CLOCK_OFFSET_S = 1234.5  # the MABX clock starts elsewhere; only differences matter

DATAGRAM_COUNTERS = ("accepted", "heartbeats", "rejected", "duplicates", "reorders", "implausible_jumps", "late")


def report(cycle: int, sent_s: float | None = None) -> bytes:
    """The datagram of a valid cycle report, sent at ``sent_s`` on the MABX clock (default: cycle k's end)."""
    sent_s = cycle * CYCLE_S if sent_s is None else sent_s
    return encode(CycleReport(
        cycle=cycle, timestamp_us=int(sent_s * 1e6), **dict(zip(signals.OUTPUT_FIELDS, [6.0, 500.0, 0.3, 4.0])),
        **dict(zip(signals.ACTUATOR_FIELDS, signals.BASE_CALIBRATION.tolist())), engine_speed_rpm=1500.0,
        h2_energy_share_pct=math.nan, ca50_deg=math.nan, load_request_imep_bar=math.nan, status_flags=1,
        safety_stop_flags=0, load_request_valid=0))


def heartbeat(role: Role = Role.MABX, sent_s: float = 0.0) -> bytes:
    return encode(Heartbeat(cycle=0, timestamp_us=int(sent_s * 1e6), role=role))


class Host:
    """A bridge-side link fed at arrival times on the host clock; records what it passed on."""

    def __init__(self, config: LinkConfig = CONFIG) -> None:
        self.link = ReceiveLink(CycleReport, Role.MABX, config, now_s=CLOCK_OFFSET_S)
        self.fresh: list[int] = []

    def arrive(self, datagram: bytes, at_s: float) -> None:
        message = self.link.receive(datagram, CLOCK_OFFSET_S + at_s)
        if isinstance(message, CycleReport):
            self.fresh.append(message.cycle)

    def cycles(self, numbers: list[int], delay_s: float = 0.001) -> None:
        """Reports of ``numbers`` in this order, each arriving ``delay_s`` after the end of its cycle."""
        for k in numbers:
            self.arrive(report(k), k * CYCLE_S + delay_s)

    def datagram_total(self) -> int:
        return sum(getattr(self.link.counters, name) for name in DATAGRAM_COUNTERS)


@pytest.mark.parametrize("sequence, fresh, counts", [
    ([0, 1, 2, 3], [0, 1, 2, 3], {}),
    ([0, 1, 1, 2], [0, 1, 2], {"duplicates": 1}),
    ([0, 1, 4, 5], [0, 1, 4, 5], {"gaps": 2}),
    ([0, 2, 1, 3], [0, 2, 3], {"gaps": 1, "reorders": 1}),
    ([0, 2, 1, 1, 3], [0, 2, 3], {"gaps": 1, "reorders": 1, "duplicates": 1}),
    ([5, 6, 0, 7], [5, 6, 7], {"reorders": 1}),  # the first report sets the start: no gaps before it
    ([3, 2, 1, 0], [3], {"reorders": 3}),
])
def test_only_fresh_cycles_pass_and_sequence_faults_are_counted(sequence, fresh, counts):
    host = Host()
    host.cycles(sequence)
    assert host.fresh == fresh
    expected = {"accepted": len(fresh), "duplicates": 0, "reorders": 0, "gaps": 0, **counts}
    assert {name: getattr(host.link.counters, name) for name in expected} == expected
    assert host.link.counters.received == len(sequence) == host.datagram_total()
    assert host.link.newest_cycle == max(sequence)


FAR = 10**12
"""A cycle number far beyond the default ``max_jump`` (1000) of any other in these sequences."""


@pytest.mark.parametrize("sequence, fresh, counts", [
    pytest.param([0, 1, FAR, 2, 3], [0, 1, 2, 3], {"implausible_jumps": 1}, id="one stray far ahead"),
    pytest.param([0, 1, 1001, 1002], [0, 1, 1001, 1002], {"gaps": 999}, id="a jump of max_jump is taken"),
    pytest.param([0, 1, 1002, 2], [0, 1, 2], {"implausible_jumps": 1}, id="one more is not"),
    pytest.param([0, 1, FAR, FAR + 1, FAR + 3, FAR + 4], [0, 1, FAR + 3, FAR + 4],
                 {"implausible_jumps": 2, "resyncs": 1}, id="a new numbering: followed at its third report"),
    pytest.param([0, 1, FAR, 2, FAR + 1, FAR + 2, 3], [0, 1, 2, 3], {"implausible_jumps": 3},
                 id="the old numbering between: not in a row"),
    pytest.param([0, 1, FAR, FAR - 5, 3 * FAR, 2], [0, 1, 2], {"implausible_jumps": 3},
                 id="stray ones that are no numbering"),
    pytest.param([FAR, 0, 1, 2, 3], [FAR, 2, 3], {"implausible_jumps": 2, "resyncs": 1}, id="a stray first datagram"),
    pytest.param([5000, 5001, 0, 1, 2, 3], [5000, 5001, 2, 3], {"implausible_jumps": 2, "resyncs": 1},
                 id="a MABX restarted after more than max_jump cycles"),
    pytest.param([500, 501, 0, 1, 502], [500, 501, 502], {"reorders": 2},
                 id="a MABX restarted within max_jump: reorders until it passes the newest"),
])
def test_a_cycle_number_far_off_the_numbering_is_not_followed_unless_it_continues(sequence, fresh, counts):
    host = Host()
    host.cycles(sequence)
    assert host.fresh == fresh
    expected = {"accepted": len(fresh), "reorders": 0, "implausible_jumps": 0, "resyncs": 0, "gaps": 0, **counts}
    assert {name: getattr(host.link.counters, name) for name in expected} == expected
    assert host.link.counters.received == len(sequence) == host.datagram_total()
    assert host.link.newest_cycle == fresh[-1]


def test_a_cycle_older_than_the_remembered_window_counts_as_reordered():
    host = Host()
    host.cycles([0, 1, SEEN_WINDOW + 5, 1, 0])
    assert host.fresh == [0, 1, SEEN_WINDOW + 5]
    assert (host.link.counters.duplicates, host.link.counters.reorders) == (0, 2)


def test_a_delayed_report_is_late_and_dropped_without_breaking_the_sequence():
    host = Host()
    host.cycles([0, 1, 2], delay_s=0.002)
    host.arrive(report(3), 3 * CYCLE_S + 0.002 + CONFIG.deadline_s + 0.01)
    host.cycles([4, 5], delay_s=0.002)
    assert host.fresh == [0, 1, 2, 4, 5]
    assert (host.link.counters.late, host.link.counters.gaps) == (1, 0)


def test_a_steady_transit_delay_is_not_late():
    host = Host()
    host.cycles(list(range(50)), delay_s=0.5)  # slower than the deadline, but every time the same
    assert host.link.counters.late == 0 and len(host.fresh) == 50


def test_a_peer_silent_past_the_timeout_is_a_fault_counted_once_per_silence():
    host = Host()
    now = CLOCK_OFFSET_S
    assert host.link.state(now + 0.5) == LinkState.OK
    assert host.link.state(now + 1.5) == LinkState.SILENT  # never heard from, that long after start
    host.cycles([0, 1])
    assert host.link.state(now + CYCLE_S + 0.5) == LinkState.OK
    for t in (1.5, 2.0, 3.0):
        assert host.link.state(now + CYCLE_S + t) == LinkState.SILENT
    assert host.link.counters.timeouts == 2
    assert host.link.silent_for_s(now + CYCLE_S + 3.0) == pytest.approx(3.0 - 0.001)


def test_a_silence_noticed_only_by_the_next_datagram_is_counted_too():
    host = Host()
    host.cycles([0, 1])
    host.cycles([40], delay_s=0.001)  # 3 s without a datagram and without a look at the state
    assert host.link.counters.timeouts == 1
    assert host.fresh == [0, 1, 40] and host.link.counters.gaps == 38


def test_heartbeats_keep_the_link_alive_and_are_passed_on():
    host = Host()
    for t in (0.5, 1.0, 1.5, 2.0):
        host.arrive(heartbeat(sent_s=t), t)
    assert host.link.state(CLOCK_OFFSET_S + 2.5) == LinkState.OK
    assert host.link.counters.heartbeats == 4 and host.link.counters.timeouts == 0


@pytest.mark.parametrize("datagram", [
    heartbeat(Role.HOST),
    encode(ActuationCommand(cycle=1, timestamp_us=0, answers_cycle=0, mode=Mode.RL_ACTIVE,
                            **dict(zip(signals.ACTUATOR_FIELDS, signals.BASE_CALIBRATION.tolist())))),
])
def test_valid_messages_for_the_other_side_are_unexpected_and_do_not_keep_the_link_alive(datagram):
    host = Host()
    host.arrive(datagram, 0.9)
    assert host.link.counters.unexpected == 1 and host.link.counters.rejected == 1
    assert host.link.state(CLOCK_OFFSET_S + 1.5) == LinkState.SILENT


def flip(datagram: bytes, byte: int) -> bytes:
    return datagram[:byte] + bytes([datagram[byte] ^ 0x10]) + datagram[byte + 1:]


@pytest.mark.parametrize("datagram, counter", [
    (b"", "bad_length"),
    (report(1)[:60], "bad_length"),
    (report(1) + b"\x00", "bad_length"),
    (flip(report(1), 0), "bad_magic"),
    (flip(report(1), 4), "bad_version"),
    (flip(report(1), 5), "unknown_type"),
    (flip(report(1), 7), "bad_length"),
    (flip(report(1), 9), "bad_crc"),
    (flip(report(1), 50), "bad_crc"),
    (flip(report(1), 130), "bad_crc"),
])
def test_a_mutated_report_is_rejected_and_counted_under_its_reason(datagram, counter):
    host = Host()
    host.cycles([0])
    host.arrive(datagram, CYCLE_S)
    host.cycles([1])
    assert host.fresh == [0, 1]
    assert getattr(host.link.counters, counter) == 1 and host.link.counters.rejected == 1
    assert host.link.counters.received == 3 == host.datagram_total()


arrivals = st.lists(st.one_of(
    st.integers(0, 200).map(report),
    st.integers(0, 10**14).map(report),   # far off, and still a timestamp in microseconds that fits
    st.binary(max_size=140),
    st.just(heartbeat()),
), max_size=60)


@given(arrivals)
def test_every_datagram_lands_in_exactly_one_counter_and_fresh_cycles_rise_but_at_a_resync(datagrams):
    host = Host(dataclasses.replace(CONFIG, deadline_s=1e9))
    for i, datagram in enumerate(datagrams):
        host.arrive(datagram, 0.01 * i)
    assert host.link.counters.received == len(datagrams) == host.datagram_total()
    assert sum(b <= a for a, b in zip(host.fresh, host.fresh[1:])) <= host.link.counters.resyncs


@pytest.mark.parametrize("field, value, match", [
    ("timeout_s", 0.0, "timeout_s=0.0: must be above 0 s"),
    ("deadline_s", -1.0, "deadline_s=-1.0"),
    ("baseline_window", 0, "baseline_window=0"),
    ("max_jump", 0, "max_jump=0: must be at least 1"),
    ("resync_after", 1, r"resync_after=1: must be at least 2 \(1 would follow every stray datagram\)"),
])
def test_link_config_refuses_nonsense(field, value, match):
    with pytest.raises(ValueError, match=match):
        LinkConfig(**{field: value})
