"""Closed-loop validation of a policy, the NMPC or the cascade: the NumPy runtime (or ``h2df_agent.nmpc.GruNmpc``,
or the selector over the shipped policies) driving the GRU plant or the virtual engine over a long load cycle, with
the env's observation builder, GRU observer, shield and objective.

The loop is the env's own (:class:`h2df_training.env.H2dfBatch`), so that what
is validated is what was trained and what the agent node runs: each cycle the
policy's action goes through the shield's bounds and rate limits onto the
plant, and the observation is built from the measured outputs. Differences
from a training episode, all in :class:`ValidationConfig`: the load cycle is
8 episodes long (5,000 cycles) or a user's CSV, and the outputs are seen
without added noise by default (as the plant node publishes them; the virtual
engine has its own cycle-to-cycle variability). The NMPC runs in the same
loop (:class:`NmpcActor`): it reads the measured outputs, the applied
actuation and the load request of each cycle instead of the observation, as
it gets them from ``EngineCycle`` and ``LoadReference`` in the node graph.
So does the cascade (:class:`CascadeActor`): each cycle every shipped policy
answers through its agent core, as the agent node runs it, and the selector
core decides what is applied, as the selector node does. Each controller call
is timed (``compute_time_us`` in the metrics; the cascade's is its agents'
and its decision's together, one after the other).

A validation run is a directory: ``bag/`` (a rosbag2 MCAP bag of the run cycle
by cycle: ``LoadReference`` on ``/h2df/reference``, ``EngineCycle`` on
``/h2df/engine_cycle``, ``Actuation`` on ``/h2df/actuation``),
``metrics.json``, ``config.json`` (the resolved configuration) and
``validation.png`` (in the style of the paper's validation figure).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from h2df_agent.agent_core import AgentCore, PolicyController, shipped_policy
from h2df_agent.fallback_map import load_fallback_map
from h2df_agent.nmpc import GruNmpc, NmpcConfig
from h2df_agent.observation import observation_scaling
from h2df_agent.policy import load_policy, observer_model, plant_sha256, policy_layout
from h2df_agent.reference import (ReferenceConfig, generate_load_reference, note_outside_trained_range,
                                  read_load_cycle_csv)
from h2df_agent.selector import FALLBACK, HOLD, OPERATING_STATES, Decision, EngineInput, Selector, SelectorConfig
from h2df_agent.shield import ABSOLUTE, actuation_to_action
from h2df_common.bag import BagWriter
from h2df_plant.gru import DEFAULT_PLANT_DIR, GruPlant, load_plant
from h2df_plant.virtual_engine import VirtualEngineParams
from h2df_common.topics import BAG_DIR

from h2df_training.env import EnvConfig, H2dfBatch, policy_env_config
from h2df_training.episode_bag import EngineCycle, LoadReference, declare_episode_topics, write_episode
from h2df_training.episode_plot import plot_episode
from h2df_training.metrics import percentile_summary
from h2df_training.plant_cores import VirtualEngineCore, make_plant_core
from h2df_training.rollout import episode_metrics, plant_variability_floor, run_closed_loop
from h2df_training.run_files import new_run_dir, write_json


@dataclass(frozen=True)
class ValidationConfig:
    """How a policy is validated."""

    n_cycles: int = 8 * EnvConfig().episode_cycles
    """Cycles of the generated load cycle: 8 training episodes (5,000), as the paper's validation."""
    reference_seed: int = 2024
    """Seed of the generated load cycle (a fixed one, so that every policy sees the same)."""
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    """Levels, holds and ramps of the generated load cycle (those of the training episodes)."""
    plant_seed: int = 0
    """Seed of the plant's randomness (the virtual engine's cycle-to-cycle variability) and of the noise."""
    noise_std: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """Gaussian noise added to the outputs the policy sees [IMEP bar, NOx ppm, soot mg/m^3, MPRR bar/deg];
    none by default, as the plant node publishes the GRU's outputs."""

    def __post_init__(self) -> None:
        if self.n_cycles < 1:
            raise ValueError(f"n_cycles must be at least 1, got {self.n_cycles}")
        object.__setattr__(self, "noise_std", tuple(float(v) for v in self.noise_std))


def validation_reference(reference: str | pathlib.Path, config: ValidationConfig) -> tuple[np.ndarray, int]:
    """The load cycle [bar] and its ``LoadReference.ORIGIN_*``: ``"generated"`` or a CSV file's (with a
    :class:`~h2df_agent.reference.LoadCycleNote` if it leaves the range the shipped policies were trained on)."""
    if str(reference) == "generated":
        return (generate_load_reference(config.n_cycles, np.random.default_rng(config.reference_seed),
                                        config.reference), LoadReference.ORIGIN_GENERATED)
    load_cycle = read_load_cycle_csv(reference)
    note_outside_trained_range(load_cycle)
    return load_cycle, LoadReference.ORIGIN_CSV


NO_VARIABILITY = (0.0, 0.0, 0.0, 0.0)
"""Validation adds no variability: the plant node's GRU has none, the virtual engine has its own."""


def plant_kind(plant: str | pathlib.Path) -> str:
    """What the user named as the plant under test: ``"virtual"``, the shipped virtual engine; ``"params"``, a
    virtual engine's parameter file (``.json``, of ``h2df engine fit``); else ``"gru"``, a GRU plant artifact."""
    if str(plant) == "virtual":
        return "virtual"
    return "params" if pathlib.Path(plant).suffix == ".json" else "gru"


def plant_under_test(plant: str | pathlib.Path) -> GruPlant | VirtualEngineParams | str:
    """What a validation runs on (:func:`plant_kind`), loaded and checked (``FileNotFoundError``, ``ValueError`` or
    ``PlantArtifactError`` saying what is wrong); ``"virtual"`` for the shipped virtual engine."""
    kind = plant_kind(plant)
    if kind == "virtual":
        return "virtual"
    return VirtualEngineParams.load(plant) if kind == "params" else load_plant(plant)


def actuation_loop(plant: str | pathlib.Path, cycles: int, config: ValidationConfig) -> H2dfBatch:
    """The closed loop of one engine on ``plant`` for a controller that gives actuation (absolute actions)."""
    env_config = EnvConfig(episode_cycles=cycles, noise_std=config.noise_std, variability_rel=NO_VARIABILITY,
                           augment=False, action=ABSOLUTE)
    core, _ = make_plant_core(plant_under_test(plant), 1, augment=False)
    return H2dfBatch(core, env_config, None)


def validate(policy_dir: str | pathlib.Path, plant: str | pathlib.Path, reference: str | pathlib.Path,
             config: ValidationConfig, run_dir: str | pathlib.Path, observer: str | pathlib.Path | None = None,
             progress: bool = True) -> dict:
    """Validate the policy at ``policy_dir`` on ``plant`` (:func:`plant_under_test`); write ``run_dir``.

    ``reference`` is ``"generated"`` or a CSV load cycle. ``observer``
    overrides where the trained-on plant artifact lies (state augmentation).
    Returns the metrics (as ``metrics.json``). Raises ``FileExistsError`` if
    ``run_dir`` exists and :class:`PolicyArtifactError` for an unusable policy,
    before running.
    """
    run_dir = new_run_dir(run_dir)
    policy = load_policy(policy_dir)
    load_cycle, origin = validation_reference(reference, config)
    model = observer_model(policy, observer)
    plant_arg = plant_under_test(plant)
    if isinstance(plant_arg, GruPlant) and model is not None and plant_sha256(plant) == policy.spec["plant"]["sha256"]:
        plant_arg = model   # the trained-on plant: its model observes itself, stepped in one call
    layout = policy_layout(policy)
    env_config = policy_env_config(policy, episode_cycles=len(load_cycle), noise_std=config.noise_std,
                                   variability_rel=NO_VARIABILITY, augment=model is not None)
    core, own_model = make_plant_core(plant_arg, 1, env_config.augment, None if plant_arg is model else model)
    batch = H2dfBatch(core, env_config, own_model)
    policy.require_layout(batch.builder.names,
                          *observation_scaling(env_config.augment, batch.builder.hidden_size, layout))

    head = {"controller": "policy", "policy": str(policy_dir), "algorithm": policy.algorithm, "plant": str(plant),
            "reference": str(reference), "augment": env_config.augment, "observation": layout,
            "action_mode": policy.action_mode}
    resolved = {"validation": dataclasses.asdict(config), "policy": str(policy_dir), "plant": str(plant),
                "reference": str(reference), "observer": str(observer) if observer else policy.spec["plant"]["path"],
                "env": dataclasses.asdict(env_config)}
    return _run_validation(policy.act, batch, load_cycle, origin, config, run_dir, policy.algorithm, head, resolved,
                           progress)


class NmpcActor:
    """The NMPC as the closed loop's ``act`` for one engine: it reads the batch's last cycle, not the observation.

    Each call steps the NMPC with the outputs measured in the cycle just run,
    the actuation applied in it and the load request of the next cycle (what
    the node graph's ``EngineCycle`` and ``LoadReference`` carry), and returns
    its actuation as an action; the first call of an episode resyncs the
    NMPC's observer. The solver statistics of every call are kept.
    """

    def __init__(self, nmpc: GruNmpc, batch: H2dfBatch) -> None:
        if batch.n != 1:
            raise ValueError(f"the NMPC controls one engine, the batch runs {batch.n}")
        self.nmpc, self.batch = nmpc, batch
        self.solve_s: list[float] = []
        self.iterations: list[int] = []
        self.statuses: list[str] = []

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        batch = self.batch
        result = self.nmpc.step(batch.measured[0], batch.applied[0], batch.reference[0, batch.t],
                                resync=batch.t == 0)
        self.solve_s.append(result.solve_s)
        self.iterations.append(result.iterations)
        self.statuses.append(result.status)
        return actuation_to_action(result.actuation)[None]

    def summary(self) -> dict:
        """The solver over the calls so far: solve time [us] (median, p99, max), iterations, solver statuses."""
        statuses, counts = np.unique(self.statuses, return_counts=True)
        return {"formulation": dataclasses.asdict(self.nmpc.config),
                "solve_time_us": percentile_summary(1e6 * np.array(self.solve_s)),
                "iterations_mean": float(np.mean(self.iterations)), "iterations_max": int(np.max(self.iterations)),
                "statuses": dict(zip(statuses.tolist(), counts.tolist()))}


def validate_mpc(plant: str | pathlib.Path, reference: str | pathlib.Path, config: ValidationConfig,
                 run_dir: str | pathlib.Path, nmpc_config: NmpcConfig = NmpcConfig(),
                 model: str | pathlib.Path | None = None, progress: bool = True) -> dict:
    """Validate the GRU NMPC on ``plant`` (:func:`plant_under_test`) as :func:`validate` does a policy.

    The NMPC predicts and observes with the GRU artifact ``model`` (default:
    the shipped plant, on which the shipped policies were trained). The
    metrics add the solver's statistics (:meth:`NmpcActor.summary`) under ``"mpc"``.
    """
    run_dir = new_run_dir(run_dir)
    load_cycle, origin = validation_reference(reference, config)
    model = pathlib.Path(model) if model is not None else DEFAULT_PLANT_DIR
    nmpc = GruNmpc(load_plant(model), nmpc_config)
    batch = actuation_loop(plant, len(load_cycle), config)
    actor = NmpcActor(nmpc, batch)

    head = {"controller": "mpc", "model": str(model), "plant": str(plant), "reference": str(reference)}
    resolved = {"validation": dataclasses.asdict(config), "nmpc": dataclasses.asdict(nmpc_config),
                "model": str(model), "plant": str(plant), "reference": str(reference),
                "env": dataclasses.asdict(batch.config)}
    return _run_validation(actor, batch, load_cycle, origin, config, run_dir, "mpc", head, resolved, progress,
                           extra=actor.summary)


class CascadeActor:
    """The cascade as the closed loop's ``act`` for one engine: every agent's candidate, then the selector's decision.

    Each call is one cycle of the node graph without ROS: the outputs measured
    in the cycle just run, the actuation applied in it and the load request of
    the next go to each agent's core (``h2df_agent.agent_core.AgentCore``, as
    the agent node runs it) and, with the candidates, to the selector core
    (``h2df_agent.selector.Selector``, as the selector node runs it); the
    decision's actuation is returned as an action. Every decision is kept.
    """

    def __init__(self, agents: dict[str, AgentCore], selector: Selector, batch: H2dfBatch) -> None:
        if batch.n != 1:
            raise ValueError(f"the cascade controls one engine, the batch runs {batch.n}")
        self.agents, self.selector, self.batch = agents, selector, batch
        self.decisions: list[Decision] = []
        self.candidate_us: dict[str, list[float]] = {name: [] for name in agents}
        self.decide_s: list[float] = []

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        batch, k = self.batch, self.batch.t
        measured, applied, request = batch.measured[0], batch.applied[0], float(batch.reference[0, k])
        candidates = {}
        for name, agent in self.agents.items():
            agent.on_engine_cycle(k, measured, applied)
            candidate = agent.on_reference(k + 1, request)
            if candidate is not None:
                candidates[name] = candidate.actuation
                self.candidate_us[name].append(candidate.compute_time_us)
        start = time.perf_counter()
        decision = self.selector.decide(EngineInput(k, measured, applied), request, candidates)
        self.decide_s.append(time.perf_counter() - start)
        self.decisions.append(decision)
        return actuation_to_action(decision.actuation)[None]

    def summary(self) -> dict:
        """The cascade over the calls so far: the share of cycles per source and per operating state, the
        candidates each agent had rejected, each agent's compute time and the decision's time [us]."""
        cycles = len(self.decisions)
        chosen = [d.chosen for d in self.decisions]
        states = [d.operating_state for d in self.decisions]
        rejected = {name: 0 for name in self.agents}
        for decision in self.decisions:
            for name, why in zip(decision.candidates, decision.rejections):
                rejected[name] += bool(why)
        return {"config": dataclasses.asdict(self.selector.config),
                "share_per_source": {source: chosen.count(source) / cycles
                                     for source in (*self.agents, FALLBACK, HOLD) if source in chosen},
                "share_per_operating_state": {state: states.count(state) / cycles for state in OPERATING_STATES},
                "candidates_rejected": rejected,
                "candidate_compute_time_us": {name: percentile_summary(values)
                                              for name, values in self.candidate_us.items()},
                "decide_time_us": percentile_summary(1e6 * np.array(self.decide_s))}


def validate_cascade(plant: str | pathlib.Path, reference: str | pathlib.Path, config: ValidationConfig,
                     run_dir: str | pathlib.Path, selector_config: SelectorConfig = SelectorConfig(),
                     model: str | pathlib.Path | None = None, progress: bool = True,
                     policies: dict[str, str | pathlib.Path] | None = None) -> dict:
    """Validate the cascade over the shipped policies on ``plant`` (:func:`plant_under_test`) as
    :func:`validate` does a policy.

    The agents are ``selector_config.agents`` with the policy artifacts ``policies`` names for them (default:
    their shipped policies, ``h2df_agent.agent_core.shipped_policy``), each observing with the plant it
    was trained on; the selector predicts with the GRU artifact ``model``
    (default: the shipped plant) and falls back to the shipped fallback map.
    The metrics add :meth:`CascadeActor.summary` under ``"cascade"``, and the
    bag's ``Actuation`` carries each cycle's source, agent and the selector's
    shield flags.
    """
    run_dir = new_run_dir(run_dir)
    load_cycle, origin = validation_reference(reference, config)
    model = pathlib.Path(model) if model is not None else DEFAULT_PLANT_DIR
    policies = {name: (policies or {}).get(name) or shipped_policy(name) for name in selector_config.agents}
    agents = {name: AgentCore(PolicyController(load_policy(path))) for name, path in policies.items()}
    selector = Selector(selector_config, load_plant(model), load_fallback_map())
    batch = actuation_loop(plant, len(load_cycle), config)
    actor = CascadeActor(agents, selector, batch)

    head = {"controller": "cascade", "agents": {name: str(path) for name, path in policies.items()},
            "model": str(model), "plant": str(plant), "reference": str(reference)}
    resolved = {"validation": dataclasses.asdict(config), "selector": dataclasses.asdict(selector_config),
                "agents": head["agents"], "model": str(model), "plant": str(plant), "reference": str(reference),
                "env": dataclasses.asdict(batch.config)}
    return _run_validation(actor, batch, load_cycle, origin, config, run_dir, "cascade", head, resolved, progress,
                           extra=actor.summary, decisions=actor.decisions)


def _run_validation(act: Callable[[np.ndarray], np.ndarray], batch: H2dfBatch, load_cycle: np.ndarray, origin: int,
                    config: ValidationConfig, run_dir: pathlib.Path, agent: str, head: dict, resolved: dict,
                    progress: bool, extra: Callable[[], dict] | None = None,
                    decisions: Sequence[Decision] | None = None) -> dict:
    """Run ``act`` on ``batch`` over ``load_cycle`` and write ``run_dir``; return the metrics.

    The metrics are ``head`` (what was validated), the episode's metrics, the
    controller's ``compute_time_us`` per cycle and, after the run,
    ``extra()`` under ``agent``; ``resolved`` becomes ``config.json``.
    ``decisions``, filled by ``act`` one per cycle (the cascade's), add their
    shield flags to the loop's own and their sources to the bag.
    """
    rollout = run_closed_loop(act, batch, [np.random.default_rng(config.plant_seed)],
                              reference=np.append(load_cycle, load_cycle[-1])[None], progress=progress)
    if decisions is not None:
        rollout.shield_flags[0] |= np.array([d.shield_flags for d in decisions], np.uint32)
    core = batch.core
    virtual = isinstance(core, VirtualEngineCore)
    metrics = {**head, **episode_metrics(rollout, 0, core.engine.params if virtual else None),
               "variability_floor": plant_variability_floor(rollout, core.engine.params if virtual else None),
               "compute_time_us": percentile_summary(1e6 * rollout.compute_s)}
    if extra is not None:
        metrics[agent] = extra()

    run_dir.mkdir(parents=True)
    custom = {"controller": head.get("policy", agent), "plant": head["plant"], "reference": head["reference"],
              "cycle": "0 is the settled start; the controller acts from cycle 1"}
    with BagWriter(run_dir / BAG_DIR, custom) as bag:
        declare_episode_topics(bag)
        write_episode(bag, rollout, 0, agent, "virtual_engine" if virtual else "gru_plant", origin,
                      EngineCycle.SOURCE_UNKNOWN if virtual else EngineCycle.SOURCE_GRU_PLANT, decisions=decisions)
    write_json(run_dir / "config.json", resolved)
    write_json(run_dir / "metrics.json", metrics)
    plot_episode(run_dir / "validation.png", rollout, 0,
                 f"{agent.upper()} on {'the virtual engine' if virtual else 'the GRU plant'}: IMEP RMSE "
                 f"{metrics['imep_rmse_bar']:.3f} bar, {metrics['cycles_above_any_hard_limit']} cycles above a hard "
                 "limit")
    return metrics
