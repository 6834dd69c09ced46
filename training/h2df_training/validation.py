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
import json
import pathlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import matplotlib
import numpy as np
from h2df_agent.agent_core import AgentCore, PolicyController, shipped_policy
from h2df_agent.fallback_map import load_fallback_map
from h2df_agent.nmpc import GruNmpc, NmpcConfig
from h2df_agent.objective import RewardTerms
from h2df_agent.observation import observation_scaling
from h2df_agent.policy import load_policy, observer_model, plant_sha256, policy_layout
from h2df_agent.reference import ReferenceConfig, generate_load_reference, read_load_cycle_csv
from h2df_agent.selector import FALLBACK, HOLD, OPERATING_STATES, Decision, EngineInput, Selector, SelectorConfig
from h2df_agent.shield import ABSOLUTE, actuation_to_action
from h2df_plant import signals
from h2df_plant.bag import BagWriter, message_class
from h2df_plant.gru import DEFAULT_PLANT_DIR, load_plant
from h2df_plant.stamps import stamp_from_ns
from h2df_plant.topics import ACTUATION_TOPIC, BAG_DIR, ENGINE_CYCLE_TOPIC, MESSAGE_TYPES, REFERENCE_TOPIC
from h2df_plant.virtual_engine import fuel_energy, open_loop
from tqdm import tqdm

from h2df_training.env import EnvConfig, H2dfBatch, VirtualEngineCore, make_plant_core, policy_env_config
from h2df_training.metrics import closed_loop_metrics, percentile_summary, variability_floor

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)

EngineCycle = message_class(MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
Actuation = message_class(MESSAGE_TYPES[ACTUATION_TOPIC])
LoadReference = message_class(MESSAGE_TYPES[REFERENCE_TOPIC])
Header = message_class("std_msgs/msg/Header")

CYCLE_NS = round(signals.CYCLE_TIME_S * 1e9)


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


@dataclass
class Rollout:
    """n closed-loop episodes of T cycles, cycle by cycle (arrays (n, T, ...)), and the settled start before them.

    Cycle t + 1 of an episode (index t) ran with the load request
    ``reference[:, t]``; the policy's ``action[:, t]`` answered the cycle before
    it and went through the shield to ``applied[:, t]``, which gave the
    true ``outputs[:, t]``, seen as ``measured[:, t]``.
    """

    reference: np.ndarray
    """(n, T) load request of each cycle [bar]."""
    action: np.ndarray
    """(n, T, 4) the policy's action in [-1, 1]."""
    applied: np.ndarray
    """(n, T, 4) the actuation applied (after the shield), message units."""
    shield_flags: np.ndarray
    """(n, T) ``Actuation.SHIELD_*`` bits of the applied actuation."""
    outputs: np.ndarray
    """(n, T, 4) the plant's outputs [IMEP bar, NOx ppm, soot mg/m^3, MPRR bar/deg]."""
    measured: np.ndarray
    """(n, T, 4) the outputs as the policy saw them (with the configured noise)."""
    reward_terms: np.ndarray
    """(n, T, len(RewardTerms.NAMES)) each reward term per cycle."""
    h2_energy_share_pct: np.ndarray | None
    """(n, T) hydrogen energy share [%] where the plant models it, else ``None``."""
    start_measured: np.ndarray
    """(n, 4) the outputs of the settled cycle 0 the first action answers."""
    start_applied: np.ndarray
    """(n, 4) the actuation of cycle 0."""
    compute_s: np.ndarray
    """(T,) wall time of each controller call [s] (one call acts for all n engines)."""

    @property
    def cycles(self) -> int:
        """Cycles per episode, T."""
        return self.reference.shape[1]


def run_closed_loop(act: Callable[[np.ndarray], np.ndarray], batch: H2dfBatch,
                    rngs: Sequence[np.random.Generator], reference: np.ndarray | None = None,
                    progress: bool = False) -> Rollout:
    """Run one episode of every engine of ``batch`` with ``act`` (observations (n, d) -> actions (n, 4)).

    ``rngs`` (one per engine) draw the plant's randomness and the noise, and
    the load reference unless ``reference`` (n, T + 1) is given (the last
    column is only the final observation's 'reference now').
    """
    observation = batch.reset(rngs, reference=reference)
    n, cycles = batch.n, batch.config.episode_cycles
    start_measured, start_applied = batch.measured.copy(), batch.applied.copy()
    action, applied, outputs, measured = (np.empty((n, cycles, len(signals.ACTUATORS))) for _ in range(4))
    shield_flags = np.empty((n, cycles), np.uint32)
    terms = np.empty((n, cycles, len(RewardTerms.NAMES)))
    share = None if batch.core.h2_energy_share_pct is None else np.empty((n, cycles))
    compute_s = np.empty(cycles)
    for t in tqdm(range(cycles), desc="closed loop", unit="cycle", disable=not progress):
        start = time.perf_counter()
        action[:, t] = act(observation)
        compute_s[t] = time.perf_counter() - start
        observation = batch.step(action[:, t])
        applied[:, t], shield_flags[:, t] = batch.applied, batch.shield_flags
        outputs[:, t], measured[:, t] = batch.outputs, batch.measured
        terms[:, t] = batch.terms.values.T
        if share is not None:
            share[:, t] = batch.core.h2_energy_share_pct
    return Rollout(reference=batch.reference[:, :cycles].copy(), action=action, applied=applied,
                   shield_flags=shield_flags, outputs=outputs, measured=measured, reward_terms=terms,
                   h2_energy_share_pct=share, start_measured=start_measured, start_applied=start_applied,
                   compute_s=compute_s)


def episode_metrics(rollout: Rollout, index: int = 0, fuel_params=None) -> dict:
    """Tracking, limits, means, fuel use, return and shield activity of episode ``index``.

    ``fuel_params`` (the virtual engine's parameters) adds the injected fuel
    masses from its injector model; the GRU plant does not model them.
    """
    share = rollout.h2_energy_share_pct
    metrics = closed_loop_metrics(rollout.reference[index], rollout.outputs[index], rollout.applied[index],
                                  rollout.shield_flags[index], None if share is None else share[index])
    if fuel_params is not None:
        main, pilot, h2 = fuel_energy(fuel_params, rollout.applied[index])
        metrics["fuel"]["diesel_mg_per_cycle"] = float(np.mean(main + pilot) / fuel_params.lhv_diesel_j_per_mg)
        metrics["fuel"]["h2_mg_per_cycle"] = float(np.mean(h2) / fuel_params.lhv_h2_j_per_mg)
    return {**metrics, "return": float(rollout.reward_terms[index, :, -1].sum()),
            "reward_terms": dict(zip(RewardTerms.NAMES, rollout.reward_terms[index].sum(axis=0).tolist()))}


def plant_variability_floor(rollout: Rollout, virtual_engine=None, index: int = 0) -> dict:
    """:func:`h2df_training.metrics.variability_floor` of episode ``index``: the IMEP the plant gave against its
    mean response to the same actuation (the virtual engine's without variability, for ``virtual_engine``
    its parameters; a plant without variability is its own mean response: the floor is zero)."""
    imep = rollout.outputs[index, :, 0]
    mean_response = imep
    if virtual_engine is not None:
        actuation = np.concatenate([rollout.start_applied[index][None], rollout.applied[index]])
        mean_response = open_loop(virtual_engine, actuation)[0][1:, 0]
    return variability_floor(rollout.reference[index], imep, mean_response)


def declare_episode_topics(bag: BagWriter) -> None:
    """Declare the three topics :func:`write_episode` writes."""
    for topic in (REFERENCE_TOPIC, ENGINE_CYCLE_TOPIC, ACTUATION_TOPIC):
        bag.add_topic(topic, MESSAGE_TYPES[topic])


def write_episode(bag: BagWriter, rollout: Rollout, index: int, agent: str, frame_id: str,
                  reference_origin: int, source: int, first_cycle: int = 0,
                  decisions: Sequence[Decision] | None = None) -> int:
    """Write episode ``index`` cycle by cycle into ``bag`` (topics declared); return the next free cycle number.

    Cycle ``first_cycle`` is the settled start; cycle ``first_cycle + t + 1``
    is index t of the rollout. Per cycle k: its ``LoadReference`` and the
    ``Actuation`` for it (answering k - 1), stamped at the start of k, and the
    ``EngineCycle`` (measured outputs, applied actuation), stamped at its end,
    as the node graph publishes them. The actuation's source is ``agent``,
    or with ``decisions`` (the selector's, one per index) each decision's
    source and agent, as the selector node publishes them.
    """
    share = rollout.h2_energy_share_pct
    reference = np.concatenate([rollout.reference[index, :1], rollout.reference[index]])
    measured = np.concatenate([rollout.start_measured[index][None], rollout.measured[index]])
    applied = np.concatenate([rollout.start_applied[index][None], rollout.applied[index]])
    for t in range(rollout.cycles + 1):
        cycle = first_cycle + t
        start_ns, end_ns = cycle * CYCLE_NS, (cycle + 1) * CYCLE_NS
        bag.write(REFERENCE_TOPIC, start_ns, LoadReference(
            header=Header(stamp=stamp_from_ns(start_ns), frame_id=frame_id), cycle=cycle, origin=reference_origin,
            imep_ref_bar=float(reference[t])))
        if t > 0:
            decision = decisions[t - 1] if decisions is not None else None
            bag.write(ACTUATION_TOPIC, start_ns, Actuation(
                header=Header(stamp=stamp_from_ns(start_ns), frame_id=frame_id), cycle=cycle, answers_cycle=cycle - 1,
                source=Actuation.SOURCE_AGENT if decision is None else decision.source,
                agent=agent if decision is None else decision.agent,
                **{f: float(v) for f, v in zip(signals.ACTUATOR_FIELDS, applied[t])},
                shield_flags=int(rollout.shield_flags[index, t - 1])))
        bag.write(ENGINE_CYCLE_TOPIC, end_ns, EngineCycle(
            header=Header(stamp=stamp_from_ns(end_ns), frame_id=frame_id), cycle=cycle, source=source,
            **{f: float(v) for f, v in zip(signals.OUTPUT_FIELDS, measured[t])},
            **{f: float(v) for f, v in zip(signals.ACTUATOR_FIELDS, applied[t])},
            engine_speed_rpm=signals.ENGINE_SPEED_RPM,
            h2_energy_share_pct=float(share[index, t - 1]) if share is not None and t > 0 else float("nan"),
            ca50_deg=float("nan"), load_request_valid=False, load_request_imep_bar=float("nan"),
            status_flags=EngineCycle.STATUS_RL_ACTIVE if t > 0 else 0, safety_stop_flags=0))
    return first_cycle + rollout.cycles + 1


def plot_episode(path: pathlib.Path, rollout: Rollout, index: int = 0, title: str = "") -> None:
    """The paper's validation figure: reference and IMEP, the four actuators, NOx and MPRR with their limits."""
    time_s = (np.arange(rollout.cycles) + 1) * signals.CYCLE_TIME_S
    panels = 2 + len(signals.ACTUATORS) + 1
    figure, axes = plt.subplots(panels, 1, figsize=(12, 2.0 * panels), sharex=True)
    imep = signals.output("imep")
    axes[0].plot(time_s, rollout.reference[index], color="k", lw=1.0, ls="--", label="reference")
    axes[0].plot(time_s, rollout.outputs[index, :, 0], color="tab:blue", lw=0.8, label="IMEP")
    axes[0].set_ylabel(f"IMEP [{imep.unit}]")
    axes[0].legend(loc="upper right", ncol=2)
    for ax, i, a in zip(axes[1:], range(len(signals.ACTUATORS)), signals.ACTUATORS):
        ax.plot(time_s, rollout.applied[index, :, i], color="tab:green", lw=0.8)
        ax.axhline(a.lower, color="0.6", lw=0.6, ls=":")
        ax.axhline(a.upper, color="0.6", lw=0.6, ls=":")
        ax.set_ylabel(f"{a.name} [{a.unit}]")
    for ax, name in zip(axes[-2:], ("nox", "mprr")):
        o = signals.output(name)
        ax.plot(time_s, rollout.outputs[index, :, signals.OUTPUT_NAMES.index(name)], color="tab:purple", lw=0.8)
        ax.axhline(o.hard_limit, color="tab:red", lw=1.0, label="hard limit")
        ax.axhline(o.soft_limit, color="tab:orange", lw=1.0, ls="--", label="soft limit")
        ax.set_ylabel(f"{name} [{o.unit}]")
        ax.legend(loc="upper right", ncol=2)
    axes[-1].set_xlabel("time [s]")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def validation_reference(reference: str | pathlib.Path, config: ValidationConfig) -> tuple[np.ndarray, int]:
    """The load cycle [bar] and its ``LoadReference.ORIGIN_*``: ``"generated"`` or a CSV file's."""
    if str(reference) == "generated":
        return (generate_load_reference(config.n_cycles, np.random.default_rng(config.reference_seed),
                                        config.reference), LoadReference.ORIGIN_GENERATED)
    return read_load_cycle_csv(reference), LoadReference.ORIGIN_CSV


NO_VARIABILITY = (0.0, 0.0, 0.0, 0.0)
"""Validation adds no variability: the plant node's GRU has none, the virtual engine has its own."""


def actuation_loop(plant: str | pathlib.Path, cycles: int, config: ValidationConfig) -> H2dfBatch:
    """The closed loop of one engine on ``plant`` for a controller that gives actuation (absolute actions)."""
    env_config = EnvConfig(episode_cycles=cycles, noise_std=config.noise_std, variability_rel=NO_VARIABILITY,
                           augment=False, action=ABSOLUTE)
    core, _ = make_plant_core("virtual" if str(plant) == "virtual" else load_plant(plant), 1, augment=False)
    return H2dfBatch(core, env_config, None)


def validate(policy_dir: str | pathlib.Path, plant: str | pathlib.Path, reference: str | pathlib.Path,
             config: ValidationConfig, run_dir: str | pathlib.Path, observer: str | pathlib.Path | None = None,
             progress: bool = True) -> dict:
    """Validate the policy at ``policy_dir`` on ``plant`` (a GRU artifact or ``"virtual"``); write ``run_dir``.

    ``reference`` is ``"generated"`` or a CSV load cycle. ``observer``
    overrides where the trained-on plant artifact lies (state augmentation).
    Returns the metrics (as ``metrics.json``). Raises ``FileExistsError`` if
    ``run_dir`` exists and :class:`PolicyArtifactError` for an unusable policy,
    before running.
    """
    run_dir = _new_run_dir(run_dir)
    policy = load_policy(policy_dir)
    load_cycle, origin = validation_reference(reference, config)
    model = observer_model(policy, observer)
    virtual = str(plant) == "virtual"
    plant_arg = "virtual" if virtual else load_plant(plant)
    if not virtual and model is not None and plant_sha256(plant) == policy.spec["plant"]["sha256"]:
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
    """Validate the GRU NMPC on ``plant`` (a GRU artifact or ``"virtual"``) as :func:`validate` does a policy.

    The NMPC predicts and observes with the GRU artifact ``model`` (default:
    the shipped plant, on which the shipped policies were trained). The
    metrics add the solver's statistics (:meth:`NmpcActor.summary`) under ``"mpc"``.
    """
    run_dir = _new_run_dir(run_dir)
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
    """Validate the cascade over the shipped policies on ``plant`` (a GRU artifact or ``"virtual"``) as
    :func:`validate` does a policy.

    The agents are ``selector_config.agents`` with the policy artifacts ``policies`` names for them (default:
    their shipped policies, ``h2df_agent.agent_core.shipped_policy``), each observing with the plant it
    was trained on; the selector predicts with the GRU artifact ``model``
    (default: the shipped plant) and falls back to the shipped fallback map.
    The metrics add :meth:`CascadeActor.summary` under ``"cascade"``, and the
    bag's ``Actuation`` carries each cycle's source, agent and the selector's
    shield flags.
    """
    run_dir = _new_run_dir(run_dir)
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


def _new_run_dir(run_dir: str | pathlib.Path) -> pathlib.Path:
    """``run_dir`` as a path, if it does not exist yet (``FileExistsError`` otherwise)."""
    run_dir = pathlib.Path(run_dir)
    if run_dir.exists():
        raise FileExistsError(f"{run_dir} exists; a run directory is never overwritten: choose another --out")
    return run_dir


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


def write_json(path: pathlib.Path, content) -> None:
    """``content`` as indented JSON (NaN refused: absent values are ``null``)."""
    path.write_text(json.dumps(content, indent=2, allow_nan=False) + "\n")

