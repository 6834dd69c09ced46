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

Plant cores (:mod:`h2df_training.plant_cores`). ``plant`` is a GRU plant
artifact path or ``GruPlant``, a list of them (several plants side by side),
``"virtual"`` or ``VirtualEngineParams`` (the virtual engine), or a
``PlantCore``. With state augmentation the observer is a GRU plant model: the
plant's own model on the GRU, ``observer`` (default the shipped plant) otherwise.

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
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils.seeding import np_random
from h2df_agent.objective import Objective, ObjectiveConfig, RewardTerms
from h2df_agent.observation import DEFAULT_LAYOUT, GruObserver, ObservationBuilder, check_layout
from h2df_agent.policy import Policy, policy_layout
from h2df_agent.reference import ReferenceConfig, generate_load_reference
from h2df_agent.shield import ACTION_MODES, DEFAULT_ACTION_MODE, bound_and_rate_limit, to_actuation
from h2df_common import signals
from h2df_plant.gru import GruPlant
from stable_baselines3.common.vec_env import VecEnv

from h2df_training.plant_cores import GruPlantCore, PlantCore, VirtualEngineCore, make_plant_core, variability_factors

ENV_ID = "H2DF-v0"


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
    variability_rel: tuple[float, float, float, float] = (0.035, 0.08, 0.2, 0.2)
    """Cycle-to-cycle variability of the GRU plant's [IMEP, NOx, soot, MPRR]: the standard deviation of the
    log-normal factor on each (0.21 bar at 6 bar IMEP); zeros: none. IMEP's as large as the virtual engine's
    (fitted to Test_502's residuals), the others a little smaller: with half of it, the policies followed the
    virtual engine's variability with the hydrogen injector (docs/control.md)."""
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
