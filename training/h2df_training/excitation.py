"""Actuator excitation for system identification: amplitude-modulated pseudo-random holds with a range stop.

Like the real data (Test_502: all four actuators change together, every 18.4
cycles on average), each hold draws a new level for every actuator, uniformly
inside the actuator bounds, and keeps it for a random number of cycles. When a
measured output passes its soft limit, the excitation backs off to the base
calibration for a while, as the test bench's range stop does, and then resumes.
:class:`SysidConfig` is a whole identification run (``h2df rig sysid``, :mod:`h2df_training.sysid`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from h2df_common import signals


@dataclass(frozen=True)
class ExcitationConfig:
    """Shape of the excitation."""

    mean_hold_cycles: float = 19.0
    """Average number of cycles a level is held (the real data: about 19)."""
    min_hold_cycles: int = 5
    """Shortest hold; holds are drawn uniformly from min_hold_cycles .. 2 * mean - min."""
    lower: tuple[float, ...] = tuple(signals.ACTUATOR_LOWER)
    """Lowest level per actuator, message units (default: the actuator bounds)."""
    upper: tuple[float, ...] = tuple(signals.ACTUATOR_UPPER)
    """Highest level per actuator, message units."""
    backoff_cycles: int = 20
    """Cycles at the base calibration after a range stop."""
    stop_limits: tuple[float, ...] = tuple(signals.OUTPUT_SOFT_LIMITS)
    """Output levels [IMEP, NOx, soot, MPRR] that trigger the range stop (default: the soft limits)."""


class Excitation:
    """Gives the actuation of each next cycle from the outputs of the last one."""

    def __init__(self, config: ExcitationConfig = ExcitationConfig(), seed: int = 0) -> None:
        lower, upper = np.array(config.lower, float), np.array(config.upper, float)
        if lower.shape != (4,) or upper.shape != (4,) or np.any(lower > upper):
            raise ValueError(f"excitation range {lower}..{upper} must be 4 values with lower <= upper")
        if np.any(lower < signals.ACTUATOR_LOWER) or np.any(upper > signals.ACTUATOR_UPPER):
            raise ValueError(f"excitation range {lower}..{upper} leaves the actuator bounds "
                             f"{signals.ACTUATOR_LOWER}..{signals.ACTUATOR_UPPER}")
        if not config.min_hold_cycles <= config.mean_hold_cycles:
            raise ValueError("mean_hold_cycles must be at least min_hold_cycles")
        self.config = config
        self._lower, self._upper = lower, upper
        self._rng = np.random.default_rng(seed)
        self._level = signals.BASE_CALIBRATION.copy()
        self._remaining = 0
        self.range_stops = 0
        """How many times the range stop backed the excitation off."""

    def next_actuation(self, last_outputs: np.ndarray | None) -> tuple[np.ndarray, bool]:
        """``(actuation, range_stop)`` for the next cycle, given the outputs measured in the last one.

        ``range_stop`` is true in the cycle the stop triggered.
        """
        stop = last_outputs is not None and bool(np.any(np.asarray(last_outputs) > self.config.stop_limits))
        if stop:
            self.range_stops += 1
            self._level = signals.BASE_CALIBRATION.copy()
            self._remaining = self.config.backoff_cycles
        elif self._remaining <= 0:
            self._level = self._rng.uniform(self._lower, self._upper)
            longest = int(round(2 * self.config.mean_hold_cycles - self.config.min_hold_cycles))
            self._remaining = int(self._rng.integers(self.config.min_hold_cycles, longest + 1))
        self._remaining -= 1
        return self._level.copy(), stop


@dataclass(frozen=True)
class SysidConfig:
    """One system-identification run."""

    cycles: int = 85_000
    """Engine cycles to record (the paper: 85,000)."""
    seed: int = 0
    """Seed of the excitation and of the virtual engine."""
    excitation: ExcitationConfig = field(default_factory=ExcitationConfig)
    """Shape of the excitation (holds, range, range stop)."""
    mabx_address: str = ""
    """Address of a real MABX; empty: start a virtual MABX on this machine."""
    mabx_port: int = 50100
    """UDP port of a real MABX (a virtual one gets a free port)."""
    local_address: str = "127.0.0.1"
    """Address this computer receives the MABX's reports on: its address on the rig's network for a real MABX."""
    local_port: int = 50101
    """UDP port the MABX sends its reports to (a virtual MABX's go to any free port)."""
    deadline_s: float = 0.5
    """Virtual MABX in lockstep: longest wait for a command before it runs its base calibration; a report delayed
    longer than this is late, and not recorded."""
    stall_timeout_s: float = 30.0
    """Give up when no cycle arrived for this long."""
