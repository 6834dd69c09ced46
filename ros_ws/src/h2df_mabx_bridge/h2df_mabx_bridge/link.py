"""The receive path that the bridge and the virtual MABX share: decode, count, and pass on only fresh messages.

A :class:`ReceiveLink` takes every datagram that arrived, in arrival order,
and counts each in exactly one of: ``accepted`` (a fresh cycle message, passed
on), ``heartbeats``, one counter per :class:`~h2df_mabx_bridge.codec.Reason`
(invalid), ``unexpected`` (valid, but not for this side), ``duplicates``,
``reorders`` and ``late``. ``gaps`` counts the cycles that never arrived
before a later one; ``timeouts`` the times the peer fell silent.

Freshness is decided on the cycle number of the header: only a cycle above
every cycle seen so far is passed on, so a repeated, reordered or stale cycle
never goes out as fresh. Lateness is measured on the sender's timestamp: a
datagram is late when its transit time (arrival minus sender timestamp)
exceeds the shortest transit of the last ``baseline_window`` datagrams by
more than ``deadline_s``; a constant offset between the two clocks, and a
slow drift, cancel out. A cycle numbering that starts again (a restarted
MABX) is not followed: its cycles count as reorders until the receiver is
restarted too.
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

    def __post_init__(self) -> None:
        if not self.timeout_s > 0.0:
            raise ValueError(f"timeout_s={self.timeout_s}: must be above 0 s")
        if not self.deadline_s > 0.0:
            raise ValueError(f"deadline_s={self.deadline_s}: must be above 0 s")
        if self.baseline_window < 1:
            raise ValueError(f"baseline_window={self.baseline_window}: must be at least 1")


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
    late: int = 0
    """A fresh cycle delayed past the deadline: not passed on."""
    gaps: int = 0
    """Cycles skipped by the sequence (a jump from k to k+3 counts 2); not a datagram counter."""
    timeouts: int = 0
    """Times the peer fell silent for longer than the timeout; not a datagram counter."""

    @property
    def rejected(self) -> int:
        """Invalid datagrams and those not for this side."""
        return sum(getattr(self, r.value) for r in Reason) + self.unexpected

    def as_dict(self) -> dict[str, int]:
        """Every counter by name, ``rejected`` included."""
        return {**dataclasses.asdict(self), "rejected": self.rejected}


class LinkState(enum.Enum):
    """Whether the peer is talking."""

    OK = "ok"
    """A valid datagram arrived within the timeout."""
    SILENT = "silent"
    """No valid datagram for longer than the timeout (or none yet, that long after start): a fault."""


class ReceiveLink:
    """Counts and filters what arrives from one peer; passes on fresh cycle messages and heartbeats."""

    def __init__(self, accepts: type, peer_role: Role, config: LinkConfig, now_s: float) -> None:
        """Take cycle messages of class ``accepts`` and heartbeats of ``peer_role``; ``now_s`` starts the timeout."""
        self.accepts = accepts
        self.peer_role = peer_role
        self.config = config
        self.counters = LinkCounters()
        self.newest_cycle: int | None = None
        """The highest cycle received so far (None before the first)."""
        self._seen = 0  # bit i: cycle newest_cycle - i has arrived
        self._transits: deque[float] = deque(maxlen=config.baseline_window)
        self._last_heard_s = now_s
        self._silent = False

    def state(self, now_s: float) -> LinkState:
        """The peer's state at ``now_s``; entering ``SILENT`` counts a timeout."""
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
        self._silent = False
        self._transits.append(now_s - message.timestamp_us * 1e-6)
        if is_heartbeat:
            self.counters.heartbeats += 1
            return message
        if not self._is_fresh(message.cycle):
            return None
        if self._transits[-1] - min(self._transits) > self.config.deadline_s:
            self.counters.late += 1
            return None
        self.counters.accepted += 1
        return message

    def _is_fresh(self, cycle: int) -> bool:
        """Whether ``cycle`` is above every cycle seen so far; counts gaps, duplicates and reorders."""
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
