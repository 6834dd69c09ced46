"""Seeded faults on the virtual MABX's outgoing cycle reports: drop, duplicate, reorder, delay, corrupt, silence.

Each report inside the fault window gets at most one fault, drawn with the
given fractions from one seeded generator, so a run is repeatable. What
happened is counted in :class:`FaultCounters`, which the virtual MABX
publishes, so a test can check that the receiver counted each fault.
"""

from __future__ import annotations

import dataclasses
import heapq
from dataclasses import dataclass, field

import numpy as np
from h2df_common.config import HELP



@dataclass(frozen=True)
class FaultConfig:
    """Which faults the virtual MABX injects into its cycle reports."""

    drop_fraction: float = field(default=0.0, metadata={HELP: "fraction of cycle reports not sent"})
    duplicate_fraction: float = field(default=0.0, metadata={HELP: "fraction of cycle reports sent twice"})
    reorder_fraction: float = field(default=0.0, metadata={
        HELP: "fraction of cycle reports held back and sent after the next one"})
    delay_fraction: float = field(default=0.0, metadata={HELP: "fraction of cycle reports sent delay_s late"})
    delay_s: float = field(default=0.2, metadata={HELP: "how long a delayed cycle report is held back, s"})
    corrupt_fraction: float = field(default=0.0, metadata={
        HELP: "fraction of cycle reports sent with one bit flipped"})
    silence_at_cycle: int = field(default=-1, metadata={
        HELP: "first cycle of a silence (nothing sent, no heartbeat); -1: none"})
    silence_cycles: int = field(default=0, metadata={HELP: "length of the silence in cycles"})
    faults_from_cycle: int = field(default=0, metadata={HELP: "first cycle that may get a fault"})
    faults_until_cycle: int = field(default=-1, metadata={
        HELP: "cycles from here on get no fault (drawn ones); -1: no end"})

    def __post_init__(self) -> None:
        fractions = {name: getattr(self, name) for name in FAULT_FRACTIONS}
        for name, value in fractions.items():
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}={value}: must be a fraction in 0..1")
        if sum(fractions.values()) > 1.0:
            raise ValueError(f"the fault fractions add up to {sum(fractions.values()):.3f}; "
                             "each report gets at most one fault, so keep their sum at most 1")
        if self.delay_s < 0.0:
            raise ValueError(f"delay_s={self.delay_s}: must be at least 0 s")
        if self.silence_cycles < 0:
            raise ValueError(f"silence_cycles={self.silence_cycles}: must be at least 0")


FAULT_FRACTIONS = ("drop_fraction", "duplicate_fraction", "reorder_fraction", "delay_fraction", "corrupt_fraction")
"""The per-report faults, in the order the draw assigns them."""


@dataclass
class FaultCounters:
    """Faults injected so far."""

    dropped: int = 0
    """Cycle reports not sent."""
    duplicated: int = 0
    """Cycle reports sent twice."""
    reordered: int = 0
    """Cycle reports sent after the next one."""
    delayed: int = 0
    """Cycle reports held back by ``delay_s``."""
    corrupted: int = 0
    """Cycle reports sent with one bit flipped."""
    silenced: int = 0
    """Cycle reports not sent because the MABX was silent."""


class FaultInjector:
    """Turns each outgoing cycle report into what actually goes on the wire, and when."""

    def __init__(self, config: FaultConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.counters = FaultCounters()
        self._rng = rng
        self._queue: list[tuple[float, int, bytes]] = []  # (release time, order, datagram)
        self._order = 0
        self._latest_release_s = -np.inf
        self._held: bytes | None = None

    def is_silent(self, cycle: int) -> bool:
        """Whether ``cycle`` lies in the silence (nothing is sent while the MABX runs it)."""
        start = self.config.silence_at_cycle
        return start >= 0 and start <= cycle < start + self.config.silence_cycles

    def submit(self, cycle: int, datagram: bytes, now_s: float) -> None:
        """Queue the report of ``cycle``, faults applied."""
        if self.is_silent(cycle):
            self.counters.silenced += 1
            return
        fault = self._draw(cycle)
        if fault == "drop_fraction":
            self.counters.dropped += 1
        elif fault == "duplicate_fraction":
            self.counters.duplicated += 1
            self._push(now_s, datagram)
            self._push(now_s, datagram)
        elif fault == "reorder_fraction" and self._held is None:
            self.counters.reordered += 1
            self._held = datagram
            return
        elif fault == "delay_fraction":
            self.counters.delayed += 1
            self._push(now_s + self.config.delay_s, datagram)
        elif fault == "corrupt_fraction":
            self.counters.corrupted += 1
            self._push(now_s, self._flip_one_bit(datagram))
        else:
            self._push(now_s, datagram)
        self.release_held(now_s)

    def release_held(self, now_s: float) -> None:
        """Queue the report held back for reordering, if any, behind everything queued so far."""
        if self._held is not None:
            self._push(max(now_s, self._latest_release_s), self._held)
            self._held = None

    def due(self, now_s: float) -> list[bytes]:
        """The datagrams whose time to go out has come, in order; they leave the queue."""
        out = []
        while self._queue and self._queue[0][0] <= now_s:
            out.append(heapq.heappop(self._queue)[2])
        return out

    @property
    def next_release_s(self) -> float | None:
        """When the next queued datagram is due, or None when nothing waits (a held report is not queued)."""
        return self._queue[0][0] if self._queue else None

    @property
    def idle(self) -> bool:
        """Nothing queued and nothing held."""
        return not self._queue and self._held is None

    def as_dict(self) -> dict[str, int]:
        """The counters by name."""
        return dataclasses.asdict(self.counters)

    def _draw(self, cycle: int) -> str | None:
        """The fault for the report of ``cycle`` (a name of ``FAULT_FRACTIONS``), or None."""
        u = self._rng.random()  # drawn for every report, so the fault of a cycle does not depend on the window
        if cycle < self.config.faults_from_cycle or 0 <= self.config.faults_until_cycle <= cycle:
            return None
        for name in FAULT_FRACTIONS:
            u -= getattr(self.config, name)
            if u < 0.0:
                return name
        return None

    def _push(self, release_s: float, datagram: bytes) -> None:
        heapq.heappush(self._queue, (release_s, self._order, datagram))
        self._order += 1
        self._latest_release_s = max(self._latest_release_s, release_s)

    def _flip_one_bit(self, datagram: bytes) -> bytes:
        corrupted = bytearray(datagram)
        bit = int(self._rng.integers(len(corrupted) * 8))
        corrupted[bit // 8] ^= 1 << (bit % 8)
        return bytes(corrupted)
