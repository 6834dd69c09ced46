"""Cycle sources behind the plant node, without ROS: the GRU surrogate and a bag replay.

Both advance one engine cycle at a time and give a :class:`CycleRecord` in
message units, so the node only translates records into ``EngineCycle``
messages and decides *when* to advance (real time or lockstep).
"""

from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass, field

import numpy as np

from h2df_common import signals
from h2df_common.msgtypes import message_class
from h2df_plant.gru import GruPlant
from h2df_common.topics import ENGINE_CYCLE_TOPIC, MESSAGE_TYPES

ENGINE_CYCLE_TYPE = MESSAGE_TYPES[ENGINE_CYCLE_TOPIC]
EngineCycle = message_class(ENGINE_CYCLE_TYPE)
"""The rosbags EngineCycle class, for its STATUS_* constants (defined once, in the .msg file)."""


WARMUP_START_IMEP_BAR = signals.output("imep").scale_mean + signals.output("imep").scale_std / 2
"""The previous-IMEP input of the GRU's first warm-up step (the middle of the published scaling's range)."""


@dataclass
class CycleRecord:
    """One engine cycle k in message units, as the plant node publishes it."""

    cycle: int
    """Cycle counter k."""
    outputs: np.ndarray
    """(4,) IMEP [bar], NOx [ppm], soot [mg/m^3], MPRR [bar/deg] measured in cycle k."""
    applied: np.ndarray
    """(4,) actuation applied in cycle k, message units."""
    status_flags: int = 0
    """EngineCycle STATUS_* bits."""
    safety_stop_flags: int = 0
    """EngineCycle SAFETY_STOP_* bits."""
    engine_speed_rpm: float = signals.ENGINE_SPEED_RPM
    h2_energy_share_pct: float = math.nan
    ca50_deg: float = math.nan
    load_request_imep_bar: float = math.nan
    """The bench's load request, NaN when there was none."""


@dataclass
class GruPlantSimulation:
    """The GRU surrogate as an engine: applies each cycle's actuation and returns the outputs.

    The model's previous-IMEP input is the IMEP it produced in the last cycle
    (without the measurement noise, which only the published outputs carry).
    Before cycle 0 it runs ``warmup_cycles`` at ``initial_actuation`` so the
    hidden state starts at that operating point.
    """

    plant: GruPlant
    initial_actuation: np.ndarray = field(default_factory=lambda: signals.BASE_CALIBRATION.copy())
    noise_std: np.ndarray = field(default_factory=lambda: np.zeros(len(signals.OUTPUTS)))
    """(4,) standard deviation of Gaussian noise added to the published outputs, message units."""
    seed: int = 0
    warmup_cycles: int = 50

    def __post_init__(self) -> None:
        self.noise_std = np.asarray(self.noise_std, float)
        if self.noise_std.shape != (len(signals.OUTPUTS),) or np.any(self.noise_std < 0):
            raise ValueError(f"noise_std must be 4 non-negative values (IMEP, NOx, soot, MPRR), got {self.noise_std}")
        self._rng = np.random.default_rng(self.seed)
        self._h = self.plant.initial_state()
        self._applied = signals.clip_to_bounds(np.asarray(self.initial_actuation, float))
        self._imep = WARMUP_START_IMEP_BAR
        for _ in range(self.warmup_cycles):
            y, self._h = self.plant.step(self._applied, self._imep, self._h)
            self._imep = float(y[0])
        self._cycle = -1

    def advance(self, actuation: np.ndarray | None) -> CycleRecord:
        """Run the next cycle with ``actuation`` (clipped to the bounds), or, for ``None``, the last one held."""
        flags = 0
        if actuation is None:
            flags |= EngineCycle.STATUS_FALLBACK_APPLIED
        else:
            actuation = np.asarray(actuation, float)
            if not np.all(np.isfinite(actuation)):
                raise ValueError(f"actuation {actuation} is not finite")
            clipped = signals.clip_to_bounds(actuation)
            if np.any(clipped != actuation):
                flags |= EngineCycle.STATUS_ACTUATOR_SATURATED
            self._applied = clipped
            flags |= EngineCycle.STATUS_RL_ACTIVE
        y, self._h = self.plant.step(self._applied, self._imep, self._h)
        self._imep = float(y[0])
        self._cycle += 1
        measured = y + self._rng.normal(0.0, 1.0, y.shape) * self.noise_std
        return CycleRecord(cycle=self._cycle, outputs=measured, applied=self._applied.copy(), status_flags=flags)


class BagReplay:
    """A bag's ``EngineCycle`` stream in cycle order, one record per ``advance``; the actuation is ignored."""

    def __init__(self, path: str | pathlib.Path) -> None:
        """Read every EngineCycle of the bag; ``ValueError`` if it has none, ``FileNotFoundError`` if it is absent."""
        from h2df_common.bag import read_messages   # here: a GRU plant node starts without the bag libraries

        messages = [m for _, _, m in read_messages(path, [ENGINE_CYCLE_TOPIC])]
        if not messages:
            raise ValueError(f"{path} has no {ENGINE_CYCLE_TYPE} messages on {ENGINE_CYCLE_TOPIC}; "
                             "replay needs a bag recorded by h2df (or made by `h2df data import`)")
        self._messages = sorted(messages, key=lambda m: m.cycle)
        self._next = 0

    def __len__(self) -> int:
        return len(self._messages)

    def advance(self, actuation: np.ndarray | None = None) -> CycleRecord | None:
        """The next recorded cycle, or ``None`` after the last one."""
        if self._next >= len(self._messages):
            return None
        m = self._messages[self._next]
        self._next += 1
        return CycleRecord(
            cycle=int(m.cycle),
            outputs=np.array([getattr(m, f) for f in signals.OUTPUT_FIELDS]),
            applied=np.array([getattr(m, f) for f in signals.ACTUATOR_FIELDS]),
            status_flags=int(m.status_flags), safety_stop_flags=int(m.safety_stop_flags),
            engine_speed_rpm=m.engine_speed_rpm, h2_energy_share_pct=m.h2_energy_share_pct,
            ca50_deg=m.ca50_deg,
            load_request_imep_bar=m.load_request_imep_bar if m.load_request_valid else math.nan)
