"""The plant cores of ``H2DF-v0``: n engines stepped together in message units, the GRU or the virtual engine.

Anything with the :class:`PlantCore` API runs the env: the GRU plant artifact
(:class:`GruPlantCore`, the default), several GRU plants side by side
(:class:`MultiPlantCore`: the engines dealt out over them in turn, so that a
policy does not learn one model's quirks) or the virtual engine
(:class:`VirtualEngineCore`); :func:`make_plant_core` makes the right one from
what a user gives. Cycle-to-cycle variability for the GRU comes from
:func:`variability_factors` (the virtual engine has its own).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
from h2df_agent.observation import GruObserver
from h2df_common import signals
from h2df_plant.gru import DEFAULT_PLANT_DIR, GruPlant, load_plant
from h2df_plant.plant_core import WARMUP_START_IMEP_BAR
from h2df_plant.virtual_engine import VirtualEngine, VirtualEngineParams


@runtime_checkable
class PlantCore(Protocol):
    """n engines stepped together, in message units: what the env needs of a plant."""

    n: int
    """How many engines."""
    h2_energy_share_pct: np.ndarray | None
    """(n,) hydrogen share of the fuel energy in the last cycle [%]; ``None`` if the plant does not model it."""

    def reset(self, actuation: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """Start every engine settled at ``actuation`` (n, 4); return the outputs (n, 4) of that last cycle.

        ``rngs`` (one per engine) seed whatever the plant draws at random.
        """

    def step(self, actuation: np.ndarray, variability: np.ndarray | None = None) -> np.ndarray:
        """Run one cycle with ``actuation`` (n, 4) within the bounds; return its outputs (n, 4).

        ``variability`` (n, 4) multiplies the outputs of a plant without its
        own cycle-to-cycle variability (the GRU); ``None``: none.
        """


class GruPlantCore:
    """The GRU plant model as n engines, stepped as the plant node steps it (``h2df_plant.plant_core``).

    Its previous-IMEP input is the IMEP it produced itself in the last cycle,
    without measurement noise. A reset warms it up for ``warmup_cycles`` at
    the starting actuation from the zero state and :data:`WARMUP_START_IMEP_BAR`.
    """

    def __init__(self, plant: GruPlant, n: int = 1, warmup_cycles: int = 50) -> None:
        self.plant, self.n, self.warmup_cycles = plant, n, warmup_cycles
        self.h2_energy_share_pct = None
        self.hidden = plant.initial_state(n)
        self._imep = np.full(n, np.nan)
        self._warm: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # actuation, hidden, outputs

    def reset(self, actuation: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """See :meth:`PlantCore.reset`; the GRU draws nothing at random."""
        if self._warm is None or not np.array_equal(self._warm[0], actuation):
            hidden, imep = self.plant.initial_state(self.n), np.full(self.n, WARMUP_START_IMEP_BAR)
            for _ in range(self.warmup_cycles):
                outputs, hidden = self.plant.step(actuation, imep, hidden)
                imep = outputs[:, 0]
            self._warm = (np.array(actuation), hidden, outputs)
        _, self.hidden, outputs = self._warm
        self._imep = outputs[:, 0]
        return outputs.copy()

    def step(self, actuation: np.ndarray, variability: np.ndarray | None = None) -> np.ndarray:
        """See :meth:`PlantCore.step`; the varied IMEP is the next cycle's previous-IMEP input."""
        outputs, self.hidden = self.plant.step(actuation, self._imep, self.hidden)
        if variability is not None:
            outputs *= variability
        self._imep = outputs[:, 0]
        return outputs

    def step_with_observer(self, actuation: np.ndarray, observer: GruObserver,
                           variability: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`step`, with the observer's step (same model) in the same batched call.

        Returns the outputs (n, 4) and what ``observer.plant.step(actuation,
        observer.imep_prev, observer.hidden)`` gives, for ``observer.accept``.
        """
        n = self.n
        outputs, hidden = self.plant.step(np.concatenate([actuation, actuation]),
                                          np.concatenate([self._imep, observer.imep_prev]),
                                          np.concatenate([self.hidden, observer.hidden]))
        plant_outputs = outputs[:n] if variability is None else outputs[:n] * variability
        self.hidden, self._imep = hidden[:n], plant_outputs[:, 0]
        return plant_outputs, outputs[n:], hidden[n:]


class MultiPlantCore:
    """Several GRU plant models side by side as one core of n engines: engine i runs model ``i % len(models)``.

    Each model's engines are one :class:`GruPlantCore`; a step runs every
    model once on its engines.
    """

    def __init__(self, models: Sequence[GruPlant], n: int, warmup_cycles: int = 50) -> None:
        if not models:
            raise ValueError("a multi-plant core needs at least one GRU plant model")
        self.n, self.models = n, tuple(models)
        self.h2_energy_share_pct = None
        self._rows = [np.arange(i, n, len(models)) for i in range(len(models))]
        if any(len(rows) == 0 for rows in self._rows):
            raise ValueError(f"{len(models)} plant models need at least as many engines, got {n}")
        self.cores = [GruPlantCore(model, len(rows), warmup_cycles) for model, rows in zip(models, self._rows)]

    def reset(self, actuation: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """See :meth:`PlantCore.reset`."""
        outputs = np.empty((self.n, len(signals.OUTPUTS)))
        for core, rows in zip(self.cores, self._rows):
            outputs[rows] = core.reset(actuation[rows], [rngs[i] for i in rows])
        return outputs

    def step(self, actuation: np.ndarray, variability: np.ndarray | None = None) -> np.ndarray:
        """See :meth:`PlantCore.step`."""
        outputs = np.empty((self.n, len(signals.OUTPUTS)))
        for core, rows in zip(self.cores, self._rows):
            outputs[rows] = core.step(actuation[rows], None if variability is None else variability[rows])
        return outputs


class VirtualEngineCore:
    """The virtual engine (``h2df_plant.virtual_engine``) as n engines in one batch.

    Its cycle-to-cycle variability is one random stream for the batch, seeded
    from the first engine's generator at each reset: n engines in one batch do
    not equal n single ones (the GRU's do).
    """

    def __init__(self, params: VirtualEngineParams | None = None, n: int = 1) -> None:
        self.n = n
        self.engine = VirtualEngine(params, batch_size=n)
        self.h2_energy_share_pct = np.full(n, np.nan)

    def reset(self, actuation: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """See :meth:`PlantCore.reset`: the engine's steady state at ``actuation``, then one cycle there."""
        self.engine.reset(seed=int(rngs[0].integers(2 ** 63)), actuation=actuation)
        return self.step(actuation)

    def step(self, actuation: np.ndarray, variability: np.ndarray | None = None) -> np.ndarray:
        """See :meth:`PlantCore.step`; the engine's own variability applies, and ``variability`` must be ``None``."""
        if variability is not None:
            raise ValueError("the virtual engine has its own cycle-to-cycle variability; give it none")
        state = self.engine.step_batch(actuation)
        self.h2_energy_share_pct = state.h2_energy_share_pct
        return state.outputs


def _gru(model: GruPlant | str | os.PathLike | None) -> GruPlant:
    """A GRU plant model from a model or an artifact path (``None``: :data:`DEFAULT_PLANT_DIR`)."""
    if isinstance(model, GruPlant):
        return model
    if model is None and not DEFAULT_PLANT_DIR.is_dir():
        raise FileNotFoundError(f"the default plant artifact {DEFAULT_PLANT_DIR} is not there: pass plant=PATH (or "
                                "observer=PATH) with an artifact of `h2df plant fit` or `h2df plant import-matlab`")
    return load_plant(DEFAULT_PLANT_DIR if model is None else model)


def make_plant_core(plant: Any, n: int, augment: bool, observer: Any = None,
                    warmup_cycles: int = 50) -> tuple[PlantCore, GruPlant | None]:
    """The plant core of n engines for ``plant`` and, with ``augment``, the observer's GRU model.

    ``plant``: ``None`` (:data:`DEFAULT_PLANT_DIR`), an artifact path or a
    ``GruPlant`` (the GRU; its model observes unless ``observer`` is given),
    a list of those (:class:`MultiPlantCore`; the first one's model observes
    unless ``observer`` is given), ``"virtual"`` or ``VirtualEngineParams``
    (the virtual engine), or a :class:`PlantCore` of n engines. ``observer``:
    a ``GruPlant`` or artifact path; default the GRU plant's own model, else
    :data:`DEFAULT_PLANT_DIR`.
    """
    if isinstance(plant, (list, tuple)):
        models = [_gru(model) for model in plant]
        core = models[0] if len(models) == 1 else MultiPlantCore(models, n, warmup_cycles)
        return make_plant_core(core, n, augment, observer if observer is not None or len(models) == 1 else models[0],
                               warmup_cycles)
    if isinstance(plant, PlantCore):
        if plant.n != n:
            raise ValueError(f"the plant core runs {plant.n} engines, the env needs {n}")
        core, own_model = plant, plant.plant if isinstance(plant, GruPlantCore) else None
    elif isinstance(plant, VirtualEngineParams) or (isinstance(plant, str) and plant == "virtual"):
        core, own_model = VirtualEngineCore(plant if isinstance(plant, VirtualEngineParams) else None, n), None
    else:
        model = _gru(plant)
        core, own_model = GruPlantCore(model, n, warmup_cycles), model
    if not augment:
        return core, None
    return core, own_model if observer is None and own_model is not None else _gru(observer)


def variability_factors(rng: np.random.Generator, cycles: int, relative: Sequence[float],
                        autocorrelation: Sequence[float]) -> np.ndarray:
    """(cycles, 4) factors ``exp(v - s^2 / 2)`` of stationary AR(1) processes ``v`` with standard deviation
    ``relative`` (s) and lag-one ``autocorrelation`` per output: log-normal, mean one, always positive."""
    s, phi = np.asarray(relative, float), np.asarray(autocorrelation, float)
    shocks = rng.standard_normal((cycles, len(s)))
    v = np.empty_like(shocks)
    v[0] = shocks[0] * s
    innovation = np.sqrt(1.0 - phi ** 2) * s
    for t in range(1, cycles):
        v[t] = phi * v[t - 1] + innovation * shocks[t]
    return np.exp(v - 0.5 * s ** 2)
