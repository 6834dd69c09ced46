"""The receive path that the bridge and the virtual MABX share: decode, count, and pass on only fresh messages.

A :class:`ReceiveLink` takes every datagram that arrived, in arrival order,
and counts each in exactly one of: ``accepted`` (a fresh cycle message, passed
on), ``heartbeats``, one counter per :class:`~h2df_mabx_bridge.codec.Reason`
(invalid), ``unexpected`` (valid, but not for this side), ``duplicates``,
``reorders``, ``implausible_jumps`` and ``late``. ``gaps`` counts the cycles
that never arrived before a later one; ``timeouts`` the times the peer fell
silent; ``resyncs`` the times the link took up a new cycle numbering;
``clock_restarts`` the times the peer's clock started again.

Freshness is decided on the cycle number of the header: only a cycle above
every cycle seen so far is passed on, so a repeated, reordered or stale cycle
never goes out as fresh. Lateness is measured on the sender's timestamp: a
datagram is late when its transit time (arrival minus sender timestamp)
exceeds the shortest transit of the last ``baseline_window`` datagrams by
more than ``deadline_s``; a constant offset between the two clocks, and a
slow drift, cancel out. A sender timestamp more than ``timeout_s`` behind the
one before cannot come from the same clock (no datagram of it is that late
and still valid): the peer restarted, its clock with it, and the baseline
starts again from this datagram (``clock_restarts``). Without that, every
datagram of a restarted peer would look late for ``baseline_window`` datagrams.

The numbering is bounded: a cycle more than ``max_jump`` cycles from the
newest, ahead or behind, is no step of the numbering the link follows. Such
a message is counted as ``implausible_jumps`` and not passed on, so one stray
datagram far ahead cannot make every later cycle look old (nor, as the first
datagram, every later one look like a jump). ``resync_after`` of them in a
row on one new numbering (each 1 to ``max_jump`` above the one before, no
cycle of the followed numbering between them: a restarted MABX) make the
link follow that numbering: the last of them is passed on as fresh and
counted in ``resyncs``. A numbering that starts again within ``max_jump`` of
the newest is not told from reordering: its cycles count as reorders until
they pass the newest.
"""

from __future__ import annotations

import dataclasses
import enum
from collections import deque
from dataclasses import dataclass

from h2df_mabx_bridge.codec import CodecError, Heartbeat, Message, Reason, Role, decode

SEEN_WINDOW = 64
"""Cycles below the newest whose arrival is remembered, to tell a duplicate from a reordered cycle."""


@dataclass(frozen=True)
class LinkConfig:
    """When the receiving side calls its peer silent and a datagram late."""

    timeout_s: float = 1.0
    """A peer that sent no valid datagram for this long is silent (a fault)."""
    deadline_s: float = 0.04
    """A fresh cycle delayed by more than this (over the shortest recent transit) is late and not passed on."""
    baseline_window: int = 200
    """Number of recent datagrams whose shortest transit time is the reference for lateness."""
    max_jump: int = 1000
    """Largest step of the cycle number, ahead or behind the newest, that is taken as the same numbering:
    80 s of engine cycles at 1500 rpm (losses, a silence or a late datagram are far shorter)."""
    resync_after: int = 3
    """Messages in a row on one new numbering that make the link follow it (the last is passed on)."""

    def __post_init__(self) -> None:
        if not self.timeout_s > 0.0:
            raise ValueError(f"timeout_s={self.timeout_s}: must be above 0 s")
        if not self.deadline_s > 0.0:
            raise ValueError(f"deadline_s={self.deadline_s}: must be above 0 s")
        if self.baseline_window < 1:
            raise ValueError(f"baseline_window={self.baseline_window}: must be at least 1")
        if self.max_jump < 1:
            raise ValueError(f"max_jump={self.max_jump}: must be at least 1")
        if self.resync_after < 2:
            raise ValueError(f"resync_after={self.resync_after}: must be at least 2 (1 would follow every stray "
                             "datagram)")


@dataclass
class LinkCounters:
    """What a receiving side has seen so far; every received datagram is in exactly one datagram counter."""

    received: int = 0
    """Datagrams received, valid or not."""
    accepted: int = 0
    """Fresh cycle messages passed on."""
    heartbeats: int = 0
    """Valid heartbeats from the peer."""
    bad_length: int = 0
    """Rejected: shorter than a header, or a length that does not match the datagram or its type."""
    bad_magic: int = 0
    """Rejected: not this protocol's magic."""
    bad_version: int = 0
    """Rejected: another protocol version."""
    unknown_type: int = 0
    """Rejected: a message type the codec does not know."""
    bad_crc: int = 0
    """Rejected: CRC mismatch (corrupted)."""
    bad_value: int = 0
    """Rejected: a field value outside its valid values (non-finite, unknown flag bits, ...)."""
    unexpected: int = 0
    """Rejected: valid, but not for this side (a message for the other direction)."""
    duplicates: int = 0
    """A cycle that had arrived before."""
    reorders: int = 0
    """A cycle older than the newest one that had not arrived before (out of order): not passed on."""
    implausible_jumps: int = 0
    """A cycle more than ``max_jump`` from the newest, ahead or behind: not passed on (unless it resyncs)."""
    late: int = 0
    """A fresh cycle delayed past the deadline: not passed on."""
    gaps: int = 0
    """Cycles skipped by the sequence (a jump from k to k+3 counts 2); not a datagram counter."""
    timeouts: int = 0
    """Times the peer fell silent for longer than the timeout; not a datagram counter."""
    resyncs: int = 0
    """Times the link took up a new numbering (its message counts as accepted); not a datagram counter."""
    clock_restarts: int = 0
    """Times the peer's timestamp went back by more than the timeout (a restarted peer): the lateness baseline
    started again; not a datagram counter."""

    @property
    def rejected(self) -> int:
        """Invalid datagrams and those not for this side."""
        return sum(getattr(self, r.value) for r in Reason) + self.unexpected

    def as_dict(self) -> dict[str, int]:
        """Every counter by name, ``rejected`` included."""
        return {**dataclasses.asdict(self), "rejected": self.rejected}


class LinkState(enum.Enum):
    """Whether the peer is talking."""

    WAITING = "waiting"
    """No valid datagram yet from a peer that is awaited (``ReceiveLink(awaits_first=True)``): no fault."""
    OK = "ok"
    """A valid datagram arrived within the timeout."""
    SILENT = "silent"
    """No valid datagram for longer than the timeout (or none yet, that long after start, from a peer not
    awaited): a fault."""


class ReceiveLink:
    """Counts and filters what arrives from one peer; passes on fresh cycle messages and heartbeats."""

    def __init__(self, accepts: type, peer_role: Role, config: LinkConfig, now_s: float,
                 awaits_first: bool = False) -> None:
        """Take cycle messages of class ``accepts`` and heartbeats of ``peer_role``; ``now_s`` starts the timeout,
        or, with ``awaits_first``, the first valid datagram does (the peer is ``WAITING`` until then)."""
        self.accepts = accepts
        self.peer_role = peer_role
        self.config = config
        self.counters = LinkCounters()
        self.newest_cycle: int | None = None
        """The highest cycle received so far (None before the first)."""
        self._seen = 0  # bit i: cycle newest_cycle - i has arrived
        self._jumps: tuple[int, int] | None = None  # the last implausible cycle and how many in a row led to it
        self._transits: deque[float] = deque(maxlen=config.baseline_window)
        self._last_timestamp_us: int | None = None   # the sender timestamp of the last valid datagram
        self._last_heard_s = now_s
        self._silent = False
        self._awaited = awaits_first
        """Whether the peer is awaited and has not sent a valid datagram yet."""

    def state(self, now_s: float) -> LinkState:
        """The peer's state at ``now_s``; entering ``SILENT`` counts a timeout."""
        if self._awaited:
            return LinkState.WAITING
        if now_s - self._last_heard_s > self.config.timeout_s:
            if not self._silent:
                self._silent = True
                self.counters.timeouts += 1
            return LinkState.SILENT
        return LinkState.OK

    def silent_for_s(self, now_s: float) -> float:
        """Seconds since the last valid datagram from the peer (or since start)."""
        return now_s - self._last_heard_s

    def receive(self, datagram: bytes, now_s: float) -> Message | None:
        """The message in ``datagram`` if it is a fresh cycle message or a heartbeat of the peer, else None.

        Never raises for any datagram; every one is counted.
        """
        self.counters.received += 1
        try:
            message = decode(datagram)
        except CodecError as error:
            setattr(self.counters, error.reason.value, getattr(self.counters, error.reason.value) + 1)
            return None
        is_heartbeat = isinstance(message, Heartbeat)
        if (is_heartbeat and message.role != self.peer_role) or not (is_heartbeat or isinstance(message, self.accepts)):
            self.counters.unexpected += 1
            return None
        self.state(now_s)
        self._last_heard_s = now_s
        self._silent = self._awaited = False
        if is_heartbeat:
            self._time(message, now_s)
            self.counters.heartbeats += 1
            return message
        if not self._is_fresh(message.cycle):
            return None
        self._time(message, now_s)
        if self._transits[-1] - min(self._transits) > self.config.deadline_s:
            self.counters.late += 1
            return None
        self.counters.accepted += 1
        return message

    def _time(self, message: Message, now_s: float) -> None:
        """Take the transit time of a heartbeat or a fresh cycle into the lateness baseline.

        Only those: a stale or implausible datagram's timestamp must not move the
        baseline. A sender timestamp more than ``timeout_s`` behind the last one
        is a restarted peer: the baseline starts again (``clock_restarts``).
        """
        if (self._last_timestamp_us is not None
                and self._last_timestamp_us - message.timestamp_us > self.config.timeout_s * 1e6):
            self._transits.clear()
            self.counters.clock_restarts += 1
        self._last_timestamp_us = message.timestamp_us
        self._transits.append(now_s - message.timestamp_us * 1e-6)

    def _is_fresh(self, cycle: int) -> bool:
        """Whether ``cycle`` is above every cycle seen so far; counts gaps, duplicates, reorders and jumps."""
        if self.newest_cycle is not None and abs(cycle - self.newest_cycle) > self.config.max_jump:
            return self._jumped(cycle)
        self._jumps = None   # a cycle of the followed numbering: a new one is no longer in a row
        if self.newest_cycle is None or cycle > self.newest_cycle:
            if self.newest_cycle is not None:
                jump = cycle - self.newest_cycle
                self.counters.gaps += jump - 1
                self._seen = (self._seen << jump) & ((1 << SEEN_WINDOW) - 1) if jump < SEEN_WINDOW else 0
            self._seen |= 1
            self.newest_cycle = cycle
            return True
        age = self.newest_cycle - cycle
        if age < SEEN_WINDOW and self._seen >> age & 1:
            self.counters.duplicates += 1
        else:
            self.counters.reorders += 1
            if age < SEEN_WINDOW:
                self._seen |= 1 << age
        return False

    def _jumped(self, cycle: int) -> bool:
        """Whether ``cycle``, off the followed numbering, completes ``resync_after`` in a row on a new one (the
        link then follows it and counts a resync); else counts an implausible jump."""
        previous, in_row = self._jumps or (None, 0)
        in_row = in_row + 1 if previous is not None and 0 < cycle - previous <= self.config.max_jump else 1
        if in_row < self.config.resync_after:
            self._jumps = (cycle, in_row)
            self.counters.implausible_jumps += 1
            return False
        self._jumps = None
        self.counters.resyncs += 1
        self.newest_cycle, self._seen = cycle, 1
        return True
