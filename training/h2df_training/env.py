"""``H2DF-v0``: the engine as a Gymnasium env, on the same plant core, observation and objective as the rig.

One step is one engine cycle (0.08 s)::

    action in [-1, 1]^4 --action mode, shield (bounds, rate limits)--> applied actuation --plant core--> outputs
    outputs + Gaussian noise = measured outputs --> GRU observer, observation builder --> observation
    reference, outputs, applied actuation and its change --> objective --> reward (each term in ``info``)

The action mode (``EnvConfig.action``: ``increment`` by default, or the
paper's ``absolute``) and the observation layout (``EnvConfig.observation``:
``rate_aware`` or ``paper``) are those of ``h2df_agent.shield`` and
``h2df_agent.observation``, so that the agent node runs a policy as it was trained.

Cycle-to-cycle variability. A real engine does not repeat a cycle: on the GRU
plant each output is multiplied by ``exp(v - s^2 / 2)``, ``v`` an AR(1)
process per output (``EnvConfig.variability_rel`` s, ``variability_autocorrelation``),
and the GRU's previous-IMEP input is the IMEP so varied, as on the engine.
The virtual engine has its own variability and takes none from the env.

An episode is ``EnvConfig.episode_cycles`` (625) cycles with a random load
reference of steps and ramps (``h2df_agent.reference``); it starts at
``EnvConfig.start_actuation`` held until the plant has settled. It always
ends by truncation (no terminal states: limits are penalised, not ended).

Plant cores. Anything with the :class:`PlantCore` API runs the env: the GRU
plant artifact (:class:`GruPlantCore`, the default), several GRU plants side
by side (:class:`MultiPlantCore`: a list of artifacts, the engines dealt out
in turn, so that a policy does not learn one model's quirks) or the virtual
engine (:class:`VirtualEngineCore`). ``plant`` is an artifact path, a ``GruPlant``,
``"virtual"``, ``VirtualEngineParams`` or a :class:`PlantCore`. With state
augmentation the observer is a GRU plant model: the plant's own model on the
GRU, ``observer`` (default :data:`DEFAULT_PLANT_DIR`) otherwise.

Use::

    import gymnasium, h2df_training.env
    env = gymnasium.make("H2DF-v0", plant="path/to/plant", augment=False, noise_std=(0.1, 20.0, 0.02, 0.5))

or ``gymnasium.make("h2df_training.env:H2DF-v0", ...)`` without the import.
Keyword arguments other than ``plant``, ``config``, ``observer`` and
``render_mode`` override fields of :class:`EnvConfig`. :class:`H2dfVecEnv` is
the same env for n plants stepped in one batched call, as a Stable-Baselines3
``VecEnv``.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils.seeding import np_random
from h2df_agent.objective import Objective, ObjectiveConfig, RewardTerms
from h2df_agent.observation import DEFAULT_LAYOUT, GruObserver, ObservationBuilder, check_layout
from h2df_agent.policy import Policy, policy_layout
from h2df_agent.reference import ReferenceConfig, generate_load_reference
from h2df_agent.shield import ACTION_MODES, DEFAULT_ACTION_MODE, bound_and_rate_limit, to_actuation
from h2df_plant import signals
from h2df_plant.gru import DEFAULT_PLANT_DIR, GruPlant, load_plant
from h2df_plant.plant_core import WARMUP_START_IMEP_BAR
from h2df_plant.virtual_engine import VirtualEngine, VirtualEngineParams
from stable_baselines3.common.vec_env import VecEnv

ENV_ID = "H2DF-v0"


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


@dataclass(frozen=True)
class EnvConfig:
    """What an episode of ``H2DF-v0`` is."""

    episode_cycles: int = 625
    """Cycles per episode (the paper's 625, 50 s)."""
    augment: bool = True
    """State augmentation: the GRU observer's 8 hidden states in the observation."""
    observation: str = DEFAULT_LAYOUT
    """The observation layout (``h2df_agent.observation.LAYOUTS``): ``rate_aware`` (with the applied actuation)
    or the paper's ``paper``."""
    action: str = DEFAULT_ACTION_MODE
    """The action mode (``h2df_agent.shield.ACTION_MODES``): ``increment`` (steps of at most the rate limit from
    the applied actuation) or the paper's ``absolute`` (the action spans the bounds)."""
    noise_std: tuple[float, float, float, float] = (0.1, 20.0, 0.02, 0.5)
    """Standard deviation of the Gaussian noise on the measured [IMEP bar, NOx ppm, soot mg/m^3, MPRR bar/deg]
    the agent sees (and the observer is fed): about 2 to 6 % of each output's 5th..95th percentile span."""
    variability_rel: tuple[float, float, float, float] = (0.02, 0.05, 0.15, 0.15)
    """Cycle-to-cycle variability of the GRU plant's [IMEP, NOx, soot, MPRR]: the standard deviation of the
    log-normal factor on each (0.12 bar at 6 bar IMEP); zeros: none. About half what the virtual engine has
    (fitted to Test_502's residuals), so that the policy learns to live with it without the virtual engine's
    own statistics."""
    variability_autocorrelation: tuple[float, float, float, float] = (0.75, 0.9, 0.7, 0.5)
    """Lag-one autocorrelation of that variability, per output."""
    start_actuation: tuple[float, float, float, float] = tuple(signals.BASE_CALIBRATION)
    """The actuation each episode starts settled at (message units); the shield's first 'last applied'."""
    warmup_cycles: int = 50
    """Cycles the GRU plant and the observer are held at the start to settle."""
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    """The load references' levels, holds and ramps (within the data's IMEP range)."""
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    """The reward's weights."""

    def __post_init__(self) -> None:
        for name in ("noise_std", "start_actuation", "variability_rel", "variability_autocorrelation"):
            values = tuple(float(v) for v in getattr(self, name))
            if len(values) != 4 or not all(np.isfinite(values)):
                raise ValueError(f"{name} needs 4 finite values, got {getattr(self, name)}")
            object.__setattr__(self, name, values)
        for name in ("noise_std", "variability_rel"):
            if min(getattr(self, name)) < 0.0:
                raise ValueError(f"{name} must not be negative, got {getattr(self, name)}")
        if not all(-1.0 < phi < 1.0 for phi in self.variability_autocorrelation):
            raise ValueError(f"variability_autocorrelation must lie in (-1, 1), got {self.variability_autocorrelation}")
        check_layout(self.observation)
        if self.action not in ACTION_MODES:
            raise ValueError(f"action is {self.action!r}; choose one of {', '.join(ACTION_MODES)}")
        start = np.array(self.start_actuation)
        if np.any(signals.clip_to_bounds(start) != start):
            raise ValueError(f"start_actuation {self.start_actuation} lies outside the actuator bounds "
                             f"{signals.ACTUATOR_LOWER.tolist()}..{signals.ACTUATOR_UPPER.tolist()}")
        if self.episode_cycles < 1 or self.warmup_cycles < 1:
            raise ValueError(f"episode_cycles and warmup_cycles must be at least 1, got {self.episode_cycles} "
                             f"and {self.warmup_cycles}")

    def replace(self, **overrides) -> EnvConfig:
        """This config with some fields replaced; a ``TypeError`` names the valid fields."""
        names = [f.name for f in dataclasses.fields(self)]
        unknown = sorted(set(overrides) - set(names))
        if unknown:
            raise TypeError(f"unknown H2DF-v0 option(s) {', '.join(unknown)}; valid: plant, config, observer, "
                            f"render_mode, {', '.join(names)}")
        return dataclasses.replace(self, **overrides)


def policy_env_config(policy: Policy, **fields) -> EnvConfig:
    """The env config that runs ``policy`` as it was trained to act: its observation layout and action mode,
    and ``fields`` (any other :class:`EnvConfig` field)."""
    return EnvConfig(observation=policy_layout(policy), action=policy.action_mode, **fields)


class H2dfBatch:
    """n engines running ``H2DF-v0`` episodes in lockstep: the env's dynamics without the Gymnasium API.

    All engines start, step and end their episodes together (episodes have a
    fixed length). After :meth:`step`, the attributes describe the cycle just
    run: ``applied``, ``shield_flags``, ``outputs`` (true), ``measured``,
    ``terms`` (:class:`RewardTerms`).
    """

    def __init__(self, core: PlantCore, config: EnvConfig, observer_model: GruPlant | None) -> None:
        if config.augment and observer_model is None:
            raise ValueError("state augmentation needs a GRU model for the observer")
        self.core, self.config, self.n = core, config, core.n
        hidden_size = observer_model.hidden_size if observer_model is not None else 0
        self.builder = ObservationBuilder(self.n, config.augment, hidden_size, config.observation)
        self.observer = GruObserver(observer_model, self.n) if config.augment else None
        self.stacked = config.augment and isinstance(core, GruPlantCore) and core.plant is observer_model
        """Whether the observer's step runs in the plant's batched call (the GRU plant observing itself)."""
        self.objective = Objective(config.objective)
        self._noise_std = np.array(config.noise_std)
        self._start = np.tile(config.start_actuation, (self.n, 1))
        cycles = config.episode_cycles
        self.reference = np.empty((self.n, cycles + 1))
        """(n, cycles + 1) the load request of each cycle [bar]; the last is the final observation's 'now'."""
        self._noise = np.empty((self.n, cycles + 1, len(signals.OUTPUTS)))
        varied = np.array(config.variability_rel)
        self._varies = bool(varied.any()) and not isinstance(core, VirtualEngineCore)
        self._variability = np.ones((self.n, cycles + 1, len(signals.OUTPUTS)))
        """(n, cycles + 1, 4) the factor of each cycle's outputs (ones where the plant does not vary)."""
        self.t = 0
        """Cycles run in this episode."""

    @property
    def done(self) -> bool:
        """Whether the episode has run all its cycles."""
        return self.t >= self.config.episode_cycles

    def reset(self, rngs: Sequence[np.random.Generator], reference: np.ndarray | None = None) -> np.ndarray:
        """Start new episodes; the first observations (n, d).

        Engine i draws its load reference and its noise from ``rngs[i]``.
        ``reference`` (n, episode_cycles + 1) [bar] is run instead of drawn
        references (validation load cycles); its last column is only the final
        observation's 'reference now'.
        """
        cycles = self.config.episode_cycles
        if reference is not None:
            reference = np.asarray(reference, dtype=float)
            if reference.shape != self.reference.shape or not np.all(np.isfinite(reference)):
                raise ValueError(f"the load reference must be {self.reference.shape} finite values [bar] (engines, "
                                 f"episode_cycles + 1), got shape {reference.shape}")
            self.reference[...] = reference
        for i, rng in enumerate(rngs):
            if reference is None:
                self.reference[i] = generate_load_reference(cycles + 1, rng, self.config.reference)
            self._noise[i] = rng.standard_normal((cycles + 1, len(signals.OUTPUTS)))
            if self._varies:
                self._variability[i] = variability_factors(rng, cycles + 1, self.config.variability_rel,
                                                           self.config.variability_autocorrelation)
        self._noise *= self._noise_std
        self.t = 0
        self.applied = self._start.copy()
        self.shield_flags = np.zeros(self.n, np.uint32)
        self.outputs = self.core.reset(self.applied, rngs)
        self.measured = self.outputs + self._noise[:, 0]
        hidden = None
        if self.observer is not None:
            hidden = self.observer.resync(self.applied, self.measured[:, 0], self.config.warmup_cycles)
        self.builder.reset(self.measured, self.reference[:, 0])
        return self.builder.observe(self.measured, self.reference[:, 0], hidden, self.applied)

    def step(self, action: np.ndarray) -> np.ndarray:
        """Run one cycle with the policy's ``action`` (n, 4) in [-1, 1]; the observations (n, d) after it."""
        previous = self.applied
        shielded = bound_and_rate_limit(to_actuation(self.config.action, action, previous), previous)
        self.applied, self.shield_flags = shielded.actuation, shielded.flags
        t = self.t
        variability = self._variability[:, t + 1] if self._varies else None
        if self.stacked:
            self.outputs, prediction, hidden = self.core.step_with_observer(self.applied, self.observer, variability)
        else:
            self.outputs = self.core.step(self.applied, variability)
        self.measured = self.outputs + self._noise[:, t + 1]
        if self.stacked:
            self.observer.accept(prediction, hidden, self.measured[:, 0])
        elif self.observer is not None:
            self.observer.step(self.applied, self.measured[:, 0])
        self.terms: RewardTerms = self.objective(self.reference[:, t], self.outputs, self.applied, previous)
        self.t = t + 1
        return self.builder.observe(self.measured, self.reference[:, t + 1],
                                    self.observer.hidden if self.observer is not None else None, self.applied)

    def cycle_info(self, index: int) -> dict[str, Any]:
        """What engine ``index`` did in the last cycle (new objects), as the env's ``info`` gives it."""
        info = {
            "cycle": self.t,
            "reference_bar": float(self.reference[index, max(self.t - 1, 0)]),
            "applied": self.applied[index].copy(),
            "shield_flags": int(self.shield_flags[index]),
            "outputs": self.outputs[index].copy(),
            "measured": self.measured[index].copy(),
        }
        if self.core.h2_energy_share_pct is not None:
            info["h2_energy_share_pct"] = float(self.core.h2_energy_share_pct[index])
        if self.t > 0:
            info["reward_terms"] = self.terms.as_dict(index)
        return info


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


def observation_space(builder: ObservationBuilder) -> spaces.Box:
    """The Box of the builder's observations: unbounded, except the GRU's hidden states in [-1, 1]."""
    hidden = np.array([name.startswith("gru_hidden_") for name in builder.names])
    return spaces.Box(low=np.where(hidden, -1.0, -np.inf).astype(np.float32),
                      high=np.where(hidden, 1.0, np.inf).astype(np.float32), dtype=np.float32)


ACTION_SPACE = spaces.Box(-1.0, 1.0, shape=(len(signals.ACTUATORS),), dtype=np.float32)
"""Actions: [doi_main, p2m, soi_main, doi_h2], each from its lower (-1) to its upper (+1) bound."""


class H2dfEnv(gymnasium.Env):
    """``H2DF-v0``: one engine (see the module docstring for the cycle, the plant and the options).

    ``info`` after a step: ``reward_terms`` (each term of the reward), the
    ``applied`` actuation, the true ``outputs``, the ``measured`` outputs the
    agent saw, ``reference_bar``, ``shield_flags``, ``cycle``, and ``h2_energy_share_pct`` where the
    plant models it (the virtual engine).
    """

    metadata = {"render_modes": []}

    def __init__(self, plant: Any = None, config: EnvConfig | None = None, *, observer: Any = None,
                 render_mode: str | None = None, **overrides) -> None:
        if render_mode is not None:
            raise ValueError(f"H2DF-v0 does not render (render_mode={render_mode!r}); plot the info instead")
        self.config = (config or EnvConfig()).replace(**overrides)
        core, observer_model = make_plant_core(plant, 1, self.config.augment, observer, self.config.warmup_cycles)
        self.batch = H2dfBatch(core, self.config, observer_model)
        self.observation_names = self.batch.builder.names
        """The observation layout: entry names in order."""
        self.observation_space = observation_space(self.batch.builder)
        self.action_space = ACTION_SPACE
        self.render_mode = None

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """A new episode (its reference and noise drawn from the env's generator); ``options`` are not used."""
        super().reset(seed=seed)
        observation = self.batch.reset([self.np_random])
        return observation[0].astype(np.float32), self.batch.cycle_info(0)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One engine cycle with ``action`` (4,) in [-1, 1]."""
        observation = self.batch.step(np.reshape(action, (1, -1)))
        return (observation[0].astype(np.float32), float(self.batch.terms.total[0]), False, self.batch.done,
                self.batch.cycle_info(0))


class H2dfVecEnv(VecEnv):
    """``H2DF-v0`` for n engines stepped in one batched call, as a Stable-Baselines3 ``VecEnv``.

    Engine i with seed ``s + i`` (``seed(s)``, then ``reset()``) gives what
    ``H2dfEnv`` reset with ``seed=s + i`` gives for the same actions, episode
    after episode (on the GRU plant; see :class:`VirtualEngineCore`). The
    episodes of all engines end together: the step that ends them returns the
    first observations of the next ones, with each engine's last observation
    in ``infos[i]["terminal_observation"]``, ``"TimeLimit.truncated"`` true and
    the episode's sum of each reward term in ``"episode_reward_terms"``.
    Between, ``infos`` are empty; :attr:`batch` holds the last cycle of every engine.
    """

    def __init__(self, n_envs: int, plant: Any = None, config: EnvConfig | None = None, *, observer: Any = None,
                 **overrides) -> None:
        self.config = (config or EnvConfig()).replace(**overrides)
        core, observer_model = make_plant_core(plant, n_envs, self.config.augment, observer,
                                               self.config.warmup_cycles)
        self.batch = H2dfBatch(core, self.config, observer_model)
        self.observation_names = self.batch.builder.names
        """The observation layout: entry names in order."""
        self.render_mode = None
        self._rngs = [np_random()[0] for _ in range(n_envs)]
        self._episode_terms = np.zeros((len(RewardTerms.NAMES), n_envs))
        self._actions = np.zeros((n_envs, len(signals.ACTUATORS)))
        super().__init__(n_envs, observation_space(self.batch.builder), ACTION_SPACE)

    def reset(self) -> np.ndarray:
        """New episodes for all engines; those given a seed by :meth:`seed` restart their generator from it."""
        for i, seed in enumerate(self._seeds):
            if seed is not None:
                self._rngs[i] = np_random(seed)[0]
        self._reset_seeds()
        self._reset_options()
        return self._start_episodes()

    def _start_episodes(self) -> np.ndarray:
        self._episode_terms[...] = 0.0
        observations = self.batch.reset(self._rngs).astype(np.float32)
        self.reset_infos = [self.batch.cycle_info(i) for i in range(self.num_envs)]
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        observations = self.batch.step(self._actions).astype(np.float32)
        terms = self.batch.terms.values
        self._episode_terms += terms
        rewards = terms[-1].astype(np.float32)
        if not self.batch.done:
            return observations, rewards, np.zeros(self.num_envs, dtype=bool), [{} for _ in range(self.num_envs)]
        infos = [{"terminal_observation": observations[i], "TimeLimit.truncated": True,
                  "episode_reward_terms": dict(zip(RewardTerms.NAMES, self._episode_terms[:, i].tolist()))}
                 for i in range(self.num_envs)]
        return self._start_episodes(), rewards, np.ones(self.num_envs, dtype=bool), infos

    def close(self) -> None:
        """Nothing to release."""

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """The attribute of this env (shared by all engines), once per index."""
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Set an attribute of this env (shared by all engines)."""
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Call a method of this env once; its result once per index."""
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper], indices=None) -> list[bool]:
        """No engine is wrapped (this env is not made of gymnasium envs)."""
        return [False for _ in self._get_indices(indices)]


gymnasium.register(ENV_ID, entry_point="h2df_training.env:H2dfEnv")
