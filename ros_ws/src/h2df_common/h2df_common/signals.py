"""The one source of truth for h2df's signals: names, units, bounds and scalings.

Every other module (the data import, the plant model, the Gymnasium env, the
shield, the nodes, the MABX codec) takes signal names, units and limits from
here. Message fields are named ``<name>_<unit>`` (for example ``imep_bar``),
which :attr:`Signal.field` gives.

Default values are those of the public H2DF NMPC (``H2dfDeepMpc``, see
``shared/data/h2df_engine/README.md``): actuator bounds, per-cycle increment
limits (given there in scaled units, converted here with the published model's
standard deviations), and hard and soft output limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ENGINE_SPEED_RPM = 1500.0
"""Nominal engine speed of the test bench."""

CYCLE_TIME_S = 120.0 / ENGINE_SPEED_RPM
"""One four-stroke engine cycle at the nominal speed: 0.08 s."""


@dataclass(frozen=True)
class Signal:
    """One actuator or output, in the units of the ROS messages."""

    name: str
    """Short name, e.g. ``"imep"``."""
    unit: str
    """Unit suffix of the message field, e.g. ``"bar"``."""
    description: str
    """What the signal is, in words."""
    scale_mean: float
    """Mean used to scale the signal, ``scaled = (x - scale_mean) / scale_std``."""
    scale_std: float
    """Standard deviation used to scale the signal."""

    @property
    def field(self) -> str:
        """Name of the message field that carries this signal, e.g. ``"imep_bar"``."""
        return f"{self.name}_{self.unit}"


@dataclass(frozen=True)
class Actuator(Signal):
    """An actuator with its hard bounds and per-cycle rate limit."""

    lower: float = 0.0
    """Smallest value the shield lets through."""
    upper: float = 0.0
    """Largest value the shield lets through."""
    max_step: float = 0.0
    """Largest change from one cycle to the next, in the signal's unit."""


@dataclass(frozen=True)
class Output(Signal):
    """A measured output with its hard and soft upper limits."""

    hard_limit: float = np.inf
    """Upper limit never to be exceeded (the safe polytope)."""
    soft_limit: float = np.inf
    """Upper limit the controller keeps away from (penalised, not forbidden)."""


# Scaling: the normalisation of the published MATLAB model
# (2024_480_to_507_GRU_normalized_post.mat, arrays "mean" and "std"; in effect
# the minimum and range of its training data), converted to message units. The
# NMPC's increment limits are given in these scaled units: max_step below is
# that limit times scale_std.
ACTUATORS: tuple[Actuator, ...] = (
    Actuator("doi_main", "ms", "main diesel injection duration",
             scale_mean=0.17004980, scale_std=0.32995020, lower=0.17, upper=0.50, max_step=0.015 * 0.32995020),
    Actuator("p2m", "us", "pilot-to-main injection separation",
             scale_mean=422.168341, scale_std=997.829623, lower=430.0, upper=1400.0, max_step=0.002 * 997.829623),
    Actuator("soi_main", "deg", "start of main injection before TDC",
             scale_mean=-9.99754741, scale_std=24.9947454, lower=-10.0, upper=10.0, max_step=0.015 * 24.9947454),
    Actuator("doi_h2", "ms", "hydrogen port-injection duration",
             scale_mean=1.50001566, scale_std=2.99890009, lower=1.5, upper=4.0, max_step=0.08 * 2.99890009),
)

OUTPUTS: tuple[Output, ...] = (
    Output("imep", "bar", "indicated mean effective pressure (engine load)",
           scale_mean=-0.71496, scale_std=12.38069, hard_limit=10.0, soft_limit=9.5),
    Output("nox", "ppm", "NOx concentration in the exhaust",
           scale_mean=11.1015539, scale_std=1488.60597, hard_limit=1800.0, soft_limit=1200.0),
    Output("soot", "mg_m3", "soot concentration in the exhaust",
           scale_mean=0.0, scale_std=10.02841196, hard_limit=1.5, soft_limit=0.8),
    Output("mprr", "bar_per_deg", "maximum pressure rise rate",
           scale_mean=0.7257, scale_std=137.0635, hard_limit=15.0, soft_limit=12.0),
)

BASE_CALIBRATION = np.array([0.37, 1050.0, -2.0, 3.2])
"""A safe mid-load actuation [doi_main ms, p2m us, soi_main deg, doi_h2 ms] near the middle of the data
(about 6.5 bar IMEP, well inside every output limit): what a plant or a virtual MABX starts from and
applies when no valid command arrived."""

ACTUATOR_NAMES: tuple[str, ...] = tuple(a.name for a in ACTUATORS)
OUTPUT_NAMES: tuple[str, ...] = tuple(o.name for o in OUTPUTS)
ACTUATOR_FIELDS: tuple[str, ...] = tuple(a.field for a in ACTUATORS)
OUTPUT_FIELDS: tuple[str, ...] = tuple(o.field for o in OUTPUTS)

ACTUATOR_LOWER = np.array([a.lower for a in ACTUATORS])
ACTUATOR_UPPER = np.array([a.upper for a in ACTUATORS])
ACTUATOR_MAX_STEP = np.array([a.max_step for a in ACTUATORS])
OUTPUT_HARD_LIMITS = np.array([o.hard_limit for o in OUTPUTS])
OUTPUT_SOFT_LIMITS = np.array([o.soft_limit for o in OUTPUTS])


def actuator(name: str) -> Actuator:
    """The actuator called ``name``; a ``KeyError`` lists the known names."""
    for a in ACTUATORS:
        if a.name == name:
            return a
    raise KeyError(f"unknown actuator {name!r}; known: {', '.join(ACTUATOR_NAMES)}")


def output(name: str) -> Output:
    """The output called ``name``; a ``KeyError`` lists the known names."""
    for o in OUTPUTS:
        if o.name == name:
            return o
    raise KeyError(f"unknown output {name!r}; known: {', '.join(OUTPUT_NAMES)}")


def clip_to_bounds(u: np.ndarray, lower: np.ndarray = ACTUATOR_LOWER, upper: np.ndarray = ACTUATOR_UPPER) -> np.ndarray:
    """Actuation ``u`` (..., 4) clipped into the actuator bounds (or the narrower ``lower``, ``upper``, each (4,))."""
    return np.minimum(np.maximum(u, lower), upper)   # a third of np.clip's cost on small arrays


def limit_rate(u: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
    """Actuation ``u`` with each per-cycle change from ``u_prev`` limited to ``ACTUATOR_MAX_STEP``."""
    return u_prev + np.minimum(np.maximum(u - u_prev, -ACTUATOR_MAX_STEP), ACTUATOR_MAX_STEP)
