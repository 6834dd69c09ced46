"""The agent's observation of the engine: one builder for training (the Gymnasium env) and the rig (the agent node).

The observation after engine cycle k, in the order of :func:`observation_names`::

    imep, nox, mprr        the outputs measured in cycle k
    imep_change, nox_change  their change from cycle k-1 to cycle k
    imep_ref               the load request for the coming cycle k+1 ("reference now")
    imep_ref_prev          the load request of cycle k ("reference last cycle")
    imep_error_prev        imep_ref_prev - imep: the tracking error of cycle k
    doi_main_applied ..    with the ``rate_aware`` layout: the actuation applied in cycle k, the four
    doi_h2_applied         actuators in signal order, each scaled onto [-1, 1] over its bounds
    imep_error_mean        with the ``rate_aware`` layout: the tracking error averaged over the last cycles
                           (an exponential mean with time constant :data:`ERROR_MEAN_CYCLES`)
    gru_hidden_0..7        with state augmentation: the GRU observer's hidden state after cycle k

Two layouts (:data:`LAYOUTS`). ``paper``: the first 8 entries, 16 with
augmentation (the paper's layout, kept for the ablation). ``rate_aware`` (the
default, :data:`DEFAULT_LAYOUT`): the paper's entries, the applied
actuation and the mean tracking error, 13 values, 21 with augmentation. A
rate-limited actuator does not go where the policy asks but where the shield
lets it; without the applied actuation the policy cannot tell where that is,
and with actions as increments (``h2df_agent.shield.ACTION_MODES``) it needs
it to know where it is going. The mean error is the integral action of a
tracking controller: a steady offset of a few hundredths of a bar drowns in
one cycle's measurement noise and variability, but not in their mean over a
dozen cycles, so the policy can see it and remove it.

Scaling. Levels use the published scaling of ``h2df_common.signals``,
``(x - scale_mean) / scale_std`` (about 0..1 over the data); the references
are scaled as IMEP. Changes and the tracking error are divided by the same
``scale_std`` and multiplied by :data:`DIFFERENCE_GAIN`, since per-cycle
changes and errors of tenths of a bar would otherwise be of order 0.01. The
hidden states are used as they are (they lie in (-1, 1)). :func:`observation_scaling`
gives each entry's offset and scale as data, so that ``scaled = (raw - offset) / scale``
can be stored with a policy and checked.

State augmentation. :class:`GruObserver` runs the plant model beside the
engine: each cycle it is stepped with the actuation that was applied and the
IMEP *measured* in the cycle before (never the true one: on the rig there is
none), so its hidden state estimates the engine's.

Everything is batched over n engines: arrays carry a leading axis of n (one
engine is n = 1). The builder and the observer keep what they need from the
last cycle; :meth:`ObservationBuilder.reset` and :meth:`GruObserver.resync`
restart them from one measured cycle (at the start, and after lost or
out-of-order cycles on the rig).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from h2df_plant.gru import GruPlant
from h2df_common.signals import ACTUATOR_LOWER, ACTUATOR_NAMES, ACTUATOR_UPPER, OUTPUT_NAMES, output

DIFFERENCE_GAIN = 10.0
"""Factor on the changes and the tracking error after dividing by the published ``scale_std``."""

RESYNC_CYCLES = 50
"""Cycles :meth:`GruObserver.resync` holds a measured cycle for; the GRU's state settles to about 1e-3 in them."""

APPLIED_NAMES: tuple[str, ...] = tuple(f"{name}_applied" for name in ACTUATOR_NAMES)
"""The entries of the applied actuation (``rate_aware`` layout), in signal order."""
ERROR_MEAN_CYCLES = 12.0
"""Time constant of the mean tracking error [cycles]: each cycle's error enters with weight 1/12."""

INPUTS: tuple[str, ...] = (*OUTPUT_NAMES, *(f"{name}_before" for name in OUTPUT_NAMES), "reference", "reference_before",
                           *APPLIED_NAMES, "error_mean")
"""What the base entries are made of: the outputs measured in cycle k, those of cycle k-1, the load request for
cycle k+1 and that of cycle k, the actuation applied in cycle k, the mean tracking error up to cycle k [bar]."""

BASE_ENTRIES: dict[str, dict[str, float]] = {
    "imep": {"imep": 1.0},
    "nox": {"nox": 1.0},
    "mprr": {"mprr": 1.0},
    "imep_change": {"imep": 1.0, "imep_before": -1.0},
    "nox_change": {"nox": 1.0, "nox_before": -1.0},
    "imep_ref": {"reference": 1.0},
    "imep_ref_prev": {"reference_before": 1.0},
    "imep_error_prev": {"reference_before": 1.0, "imep": -1.0},
    **{name: {name: 1.0} for name in APPLIED_NAMES},
    "imep_error_mean": {"error_mean": 1.0},
}
"""Every entry but the hidden states, as a weighted sum of :data:`INPUTS` (before scaling)."""

BASE_NAMES: tuple[str, ...] = tuple(BASE_ENTRIES)[:8]
"""The paper's observation entries without state augmentation, in order."""

LAYOUTS: dict[str, tuple[str, ...]] = {"paper": BASE_NAMES,
                                       "rate_aware": BASE_NAMES + APPLIED_NAMES + ("imep_error_mean",)}
"""Each layout's entries before the hidden states, in order."""
DEFAULT_LAYOUT = "rate_aware"
"""The layout the shipped policies read."""


def check_layout(layout: str) -> str:
    """``layout`` if it is one of :data:`LAYOUTS`; else ``ValueError`` naming them."""
    if layout not in LAYOUTS:
        raise ValueError(f"observation layout {layout!r} is not one of {', '.join(LAYOUTS)}")
    return layout


def hidden_names(hidden_size: int = 8) -> tuple[str, ...]:
    """The names of the GRU observer's hidden states in the observation."""
    return tuple(f"gru_hidden_{i}" for i in range(hidden_size))


def observation_names(augment: bool, hidden_size: int = 8, layout: str = DEFAULT_LAYOUT) -> tuple[str, ...]:
    """The entry names of ``layout`` in order, with or without the GRU's hidden states."""
    return LAYOUTS[check_layout(layout)] + (hidden_names(hidden_size) if augment else ())


def layout_of(names: Sequence[str]) -> tuple[str, bool, int]:
    """``(layout, augment, hidden_size)`` of an observation laid out as ``names`` (a policy's, say).

    Raises ``ValueError`` when ``names`` are no layout of this module.
    """
    names = tuple(names)
    for layout, base in LAYOUTS.items():
        hidden = len(names) - len(base)
        if names[:len(base)] == base and names[len(base):] == hidden_names(hidden):
            return layout, hidden > 0, hidden
    raise ValueError(f"the observation {list(names)} is none of the layouts {', '.join(LAYOUTS)} "
                     "(with or without the GRU's hidden states)")


def observation_scaling(augment: bool, hidden_size: int = 8, layout: str = DEFAULT_LAYOUT
                        ) -> tuple[np.ndarray, np.ndarray]:
    """``(offset, scale)`` per entry of the layout: ``observation = (raw - offset) / scale``.

    ``raw`` is in message units (bar, ppm, bar/deg, the actuators' units) for
    the base entries and the hidden state itself for the augmentation (offset
    0, scale 1). An applied actuator maps its bounds onto -1 and +1.
    """
    imep, nox, mprr = output("imep"), output("nox"), output("mprr")
    imep_diff, nox_diff = imep.scale_std / DIFFERENCE_GAIN, nox.scale_std / DIFFERENCE_GAIN
    offset = [imep.scale_mean, nox.scale_mean, mprr.scale_mean, 0.0, 0.0, imep.scale_mean, imep.scale_mean, 0.0]
    scale = [imep.scale_std, nox.scale_std, mprr.scale_std, imep_diff, nox_diff, imep.scale_std, imep.scale_std,
             imep_diff]
    if LAYOUTS[check_layout(layout)] != BASE_NAMES:
        offset += ((ACTUATOR_UPPER + ACTUATOR_LOWER) / 2.0).tolist() + [0.0]
        scale += ((ACTUATOR_UPPER - ACTUATOR_LOWER) / 2.0).tolist() + [imep_diff]
    extra = hidden_size if augment else 0
    return np.array(offset + [0.0] * extra), np.array(scale + [1.0] * extra)


class ObservationBuilder:
    """Builds the observation of n engines after each cycle from what was measured (see the module docstring).

    It remembers the outputs measured in the last cycle (for the changes) and
    the last reference (the next call's ``imep_ref_prev``); :meth:`reset`
    must set them before the first :meth:`observe`.
    """

    def __init__(self, n: int = 1, augment: bool = True, hidden_size: int = 8, layout: str = DEFAULT_LAYOUT
                 ) -> None:
        self.n, self.augment, self.hidden_size, self.layout = n, augment, hidden_size, check_layout(layout)
        self.names = observation_names(augment, hidden_size, layout)
        """The layout, entry names in order."""
        self.size = len(self.names)
        self.reads_applied = LAYOUTS[layout] != BASE_NAMES
        """Whether :meth:`observe` needs the applied actuation."""
        # The base entries as one linear map of the inputs, scaling included: inputs @ map - offset / scale.
        base = LAYOUTS[layout]
        offset, scale = observation_scaling(augment, hidden_size, layout)
        weights = np.zeros((len(INPUTS), len(base)))
        for column, name in enumerate(base):
            for term, weight in BASE_ENTRIES[name].items():
                weights[INPUTS.index(term), column] = weight
        self._map = weights / scale[:len(base)]
        self._shift = offset[:len(base)] / scale[:len(base)]
        self._inputs = np.zeros((n, len(INPUTS)))   # the rate-aware inputs stay 0 where the layout has none
        outputs = len(OUTPUT_NAMES)
        self._inputs[:, :2 * outputs + 2] = np.nan
        self._now, self._before = self._inputs[:, :outputs], self._inputs[:, outputs:2 * outputs]
        self._reference, self._reference_before = self._inputs[:, 2 * outputs], self._inputs[:, 2 * outputs + 1]
        self._applied = self._inputs[:, 2 * outputs + 2:2 * outputs + 6]
        self._error_mean = self._inputs[:, 2 * outputs + 6]

    def reset(self, measured: np.ndarray, reference: np.ndarray) -> None:
        """Restart from one measured cycle: as if the cycle before it had the same outputs and load request.

        ``measured`` (n, 4) are the outputs of that cycle in message units,
        ``reference`` (n,) its load request [bar]; the next :meth:`observe` of
        the same cycle then shows no change, and the mean error starts from zero.
        """
        self._before[...] = measured
        self._reference_before[...] = reference
        self._error_mean[...] = 0.0

    def observe(self, measured: np.ndarray, reference_now: np.ndarray, hidden: np.ndarray | None = None,
                applied: np.ndarray | None = None) -> np.ndarray:
        """The observation (n, size), a new array, after a cycle with outputs ``measured`` (n, 4).

        ``reference_now`` (n,) is the load request for the coming cycle [bar];
        ``hidden`` (n, hidden_size) the observer's state after the cycle (with
        augmentation only); ``applied`` (n, 4) the actuation applied in the
        cycle, message units (needed by the ``rate_aware`` layout, ignored by
        the ``paper`` one). Remembers ``measured`` and ``reference_now`` for
        the next cycle.
        """
        if (hidden is not None) != self.augment:
            raise ValueError("the GRU observer's hidden state is needed with state augmentation and only then: "
                             f"augment={self.augment}, hidden {'given' if hidden is not None else 'missing'}")
        if self.reads_applied:
            if applied is None:
                raise ValueError(f"the {self.layout} layout reads the applied actuation: pass applied=(n, 4)")
            self._applied[...] = applied
            self._error_mean += (self._reference_before - measured[:, 0] - self._error_mean) / ERROR_MEAN_CYCLES
        self._now[...] = measured
        self._reference[...] = reference_now
        base = self._inputs @ self._map
        base -= self._shift
        self._before[...] = measured
        self._reference_before[...] = reference_now
        return base if hidden is None else np.concatenate([base, hidden], axis=1)


class GruObserver:
    """The GRU plant model stepped beside n engines: its hidden state is the state augmentation.

    Each :meth:`step` feeds the model the actuation applied in the cycle and
    the IMEP measured in the cycle before, and remembers the IMEP measured now.
    Start it with :meth:`resync`.
    """

    def __init__(self, plant: GruPlant, n: int = 1) -> None:
        self.plant, self.n = plant, n
        self.hidden = plant.initial_state(n)
        """(n, hidden_size): the state after the last cycle."""
        self.prediction = np.full((n, len(OUTPUT_NAMES)), np.nan)
        """(n, 4): the model's outputs for the last cycle, message units (NaN before the first step)."""
        self.imep_prev = np.full(n, np.nan)
        """(n,): the IMEP measured in the last cycle [bar], the model's next previous-IMEP input."""

    def step(self, applied: np.ndarray, measured_imep: np.ndarray) -> np.ndarray:
        """Advance one cycle with the actuation ``applied`` (n, 4) in it; return the new hidden state (n, H).

        ``measured_imep`` (n,) is the IMEP measured in this cycle: it becomes
        the previous-IMEP input of the next step.
        """
        prediction, hidden = self.plant.step(applied, self.imep_prev, self.hidden)
        self.accept(prediction, hidden, measured_imep)
        return self.hidden

    def accept(self, prediction: np.ndarray, hidden: np.ndarray, measured_imep: np.ndarray) -> None:
        """Take a step computed elsewhere: ``plant.step(applied, self.imep_prev, self.hidden)`` gave these.

        For callers that step the observer's rows together with other rows of
        the same model in one batched call (the env does, with its plant);
        :meth:`step` is this with the call made here.
        """
        self.prediction, self.hidden = prediction, hidden
        self.imep_prev = np.array(measured_imep, dtype=float)

    def predict(self, actuation: np.ndarray) -> np.ndarray:
        """The model's outputs (n, 4) for the next cycle under ``actuation`` (n, 4), without advancing.

        The one-step prediction the selector checks a candidate with.
        """
        return self.plant.step(actuation, self.imep_prev, self.hidden)[0]

    def resync(self, applied: np.ndarray, measured_imep: np.ndarray, cycles: int = RESYNC_CYCLES) -> np.ndarray:
        """Restart from one measured cycle: the state after holding ``applied`` (n, 4) at ``measured_imep`` (n,).

        The model runs ``cycles`` cycles from the zero state with that
        actuation and previous IMEP, as if the engine had run steadily there;
        returns the new hidden state (n, H).
        """
        if cycles < 1:
            raise ValueError(f"resync needs at least 1 cycle, got {cycles}")
        measured_imep = np.array(measured_imep, dtype=float)
        hidden = self.plant.initial_state(self.n)
        for _ in range(cycles):
            prediction, hidden = self.plant.step(applied, measured_imep, hidden)
        self.accept(prediction, hidden, measured_imep)
        return self.hidden
