"""The selector core in a plain Python loop on the GRU plant: which agent tracks better in which operating state,
what the cascade achieves with each order, and the time of one ``Selector.decide``.

The loop is the node graph's cycle without ROS: the plant node's GRU surrogate
(``h2df_plant.plant_core.GruPlantSimulation``) publishes cycle k, each agent
(``h2df_agent.agent_core.AgentCore`` with its shipped policy) answers with its
candidate for k+1, and ``h2df_agent.selector.Selector`` decides what the plant
applies in k+1.

1. Each agent alone (``force``: the shield and the prediction still apply)
   and the fallback map alone: the IMEP error of cycle k+1 grouped by the
   operating state the selector saw at k, and the outputs' peaks per state.
2. The cascade with every combination of leaders per state, on the tuning
   load cycle and on the validation cycle of ``h2df agent validate`` (a seed
   the tuning never saw).
3. TD3 leading in transients (PPO elsewhere) with a grid of transient thresholds.
4. ``decide`` time, median and p99, over the default cascade's validation run.

    python bench/bench_selector.py [--json OUT.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import pathlib
import time
from dataclasses import asdict, dataclass

import numpy as np
from h2df_agent.agent_core import AgentCore, PolicyController, shipped_policy
from h2df_agent.fallback_map import load_fallback_map
from h2df_agent.policy import load_policy
from h2df_agent.reference import generate_load_reference
from h2df_agent.selector import FALLBACK, OPERATING_STATES, EngineInput, Selector, SelectorConfig
from h2df_common import signals
from h2df_plant.gru import DEFAULT_PLANT_DIR, load_plant
from h2df_plant.plant_core import GruPlantSimulation
from timing import machine, write_result

AGENTS = ("ppo", "td3")


@dataclass
class BenchConfig:
    """What to run."""

    cycles: int = 5000
    """Cycles per load cycle (the validation cycle's length)."""
    tuning_seed: int = 1
    """Seed of the load cycle the orders are chosen on."""
    validation_seed: int = 2024
    """Seed of the validation cycle of ``h2df agent validate`` (ValidationConfig.reference_seed)."""
    transient_step_bar: tuple[float, ...] = (0.05, 0.2, 0.5)
    """Request steps [bar per cycle] tried as the transient threshold."""
    transient_error_bar: tuple[float, ...] = (0.3, 0.6, 1.0)
    """Tracking errors [bar] tried as the transient threshold."""


@dataclass
class Run:
    """One closed-loop run, per decision t (for cycle t + 1)."""

    state: np.ndarray
    """(T,) the operating state at the decision."""
    chosen: np.ndarray
    """(T,) the source applied."""
    error: np.ndarray
    """(T,) IMEP of the cycle decided for minus its request [bar]."""
    outputs: np.ndarray
    """(T, 4) the outputs of the cycle decided for."""
    decide_us: np.ndarray
    """(T,) time of ``Selector.decide``, microseconds."""


def closed_loop(config: SelectorConfig, reference: np.ndarray, force: str = "") -> Run:
    """Run the shipped agents and the selector on the shipped GRU plant over the load cycle ``reference``."""
    plant = load_plant(DEFAULT_PLANT_DIR)
    agents = {name: AgentCore(PolicyController(load_policy(shipped_policy(name)))) for name in config.agents}
    selector = Selector(config, plant, load_fallback_map())
    selector.force = force
    simulation = GruPlantSimulation(plant)
    record = simulation.advance(None)
    steps = len(reference) - 1
    state, chosen = np.empty(steps, dtype=object), np.empty(steps, dtype=object)
    error, decide_us, outputs = np.empty(steps), np.empty(steps), np.empty((steps, len(signals.OUTPUTS)))
    for k in range(steps):
        candidates = {}
        for name, agent in agents.items():
            agent.on_engine_cycle(k, record.outputs, record.applied)
            candidate = agent.on_reference(k + 1, reference[k + 1])
            if candidate is not None:
                candidates[name] = candidate.actuation
        start = time.perf_counter()
        decision = selector.decide(EngineInput(k, record.outputs, record.applied), reference[k + 1], candidates)
        decide_us[k] = 1e6 * (time.perf_counter() - start)
        record = simulation.advance(decision.actuation)
        state[k], chosen[k] = decision.operating_state, decision.chosen
        error[k], outputs[k] = record.outputs[0] - reference[k + 1], record.outputs
    return Run(state, chosen, error, outputs, decide_us)


def rmse(error: np.ndarray) -> float:
    return float(np.sqrt(np.mean(error ** 2))) if len(error) else float("nan")


def per_state(run: Run) -> dict:
    """Cycles, IMEP RMSE and the outputs' peaks (fraction of the soft limit) per operating state."""
    result = {}
    for state in OPERATING_STATES:
        members = run.state == state
        peak = (run.outputs[members] / signals.OUTPUT_SOFT_LIMITS).max(axis=0) if members.any() else []
        result[state] = {"cycles": int(members.sum()), "imep_rmse_bar": rmse(run.error[members]),
                         "peak_of_soft_limit": dict(zip(signals.OUTPUT_NAMES, np.round(peak, 3).tolist()))}
    return result


def summary(run: Run) -> dict:
    """Overall tracking, limits and the share of each source."""
    sources, counts = np.unique(run.chosen, return_counts=True)
    return {"imep_rmse_bar": rmse(run.error),
            "cycles_above_any_hard_limit": int(np.any(run.outputs > signals.OUTPUT_HARD_LIMITS, axis=1).sum()),
            "cycles_above_any_soft_limit": int(np.any(run.outputs > signals.OUTPUT_SOFT_LIMITS, axis=1).sum()),
            "share_per_source": {s: round(int(c) / len(run.chosen), 4) for s, c in zip(sources, counts)}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=pathlib.Path, help="write the figures here")
    args = parser.parse_args()
    bench = BenchConfig()
    references = {name: generate_load_reference(bench.cycles + 1, np.random.default_rng(seed))
                  for name, seed in (("tuning", bench.tuning_seed), ("validation", bench.validation_seed))}
    default = SelectorConfig()
    result = {"config": asdict(bench), "selector_defaults": asdict(default), "single_sources": {}, "cascades": {},
              "transient_thresholds": {}}

    print("each source alone (forced): IMEP RMSE overall and per operating state (cycles) [bar]")
    for force in (*AGENTS, FALLBACK):
        runs = {name: closed_loop(default, reference, force) for name, reference in references.items()}
        result["single_sources"][force] = {name: {**summary(run), "per_state": per_state(run)}
                                           for name, run in runs.items()}
        for name, run in runs.items():
            states = result["single_sources"][force][name]["per_state"]
            print(f"  {force:8s} {name:10s} overall {rmse(run.error):.3f}  " + "  ".join(
                f"{s} {states[s]['imep_rmse_bar']:.3f} ({states[s]['cycles']})" for s in OPERATING_STATES))

    print("the cascade with each leader per state (steady, transient, near_limit): IMEP RMSE [bar]")
    for leaders in itertools.product(AGENTS, repeat=len(OPERATING_STATES)):
        orders = {f"{state}_order": (lead, *(a for a in AGENTS if a != lead))
                  for state, lead in zip(OPERATING_STATES, leaders)}
        config = dataclasses.replace(default, **orders)
        runs = {name: closed_loop(config, reference) for name, reference in references.items()}
        figures = {name: {**summary(run), "per_state": per_state(run)} for name, run in runs.items()}
        result["cascades"]["/".join(leaders)] = figures
        print(f"  {'/'.join(leaders):12s} tuning {figures['tuning']['imep_rmse_bar']:.3f}  "
              f"validation {figures['validation']['imep_rmse_bar']:.3f}  "
              f"hard-limit cycles {figures['validation']['cycles_above_any_hard_limit']}")

    print("TD3 leading in transients, with other transient thresholds (step bar, error bar): IMEP RMSE [bar]")
    for step, error in itertools.product(bench.transient_step_bar, bench.transient_error_bar):
        config = dataclasses.replace(default, steady_order=AGENTS, transient_order=AGENTS[::-1],
                                     near_limit_order=AGENTS, transient_step_bar=step, transient_error_bar=error)
        figures = {name: summary(closed_loop(config, reference)) for name, reference in references.items()}
        result["transient_thresholds"][f"{step}/{error}"] = figures
        print(f"  {step:.2f} / {error:.2f}  tuning {figures['tuning']['imep_rmse_bar']:.3f}  "
              f"validation {figures['validation']['imep_rmse_bar']:.3f}")

    run = closed_loop(default, references["validation"])
    result["default_cascade_validation"] = {**summary(run), "per_state": per_state(run)}
    result["decide_us"] = {"median": float(np.median(run.decide_us)), "p99": float(np.percentile(run.decide_us, 99)),
                           "max": float(run.decide_us.max())}
    print(f"default cascade on the validation cycle: IMEP RMSE {rmse(run.error):.3f} bar; decide "
          f"{result['decide_us']['median']:.0f} us median, {result['decide_us']['p99']:.0f} us p99")
    result["machine"] = machine()
    write_result(result, args.json)


if __name__ == "__main__":
    main()
