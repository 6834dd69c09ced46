"""Compute time per cycle of the agent core (``h2df_agent.agent_core.AgentCore``) with the shipped policies.

The core is fed a closed-loop episode of the env (engine cycle k, then the
load request for k+1) and each cycle's figures are taken:

- ``compute_time_us``: what the agent node publishes in ``PolicyAction``
  (GRU observer step, observation, policy), timed by the core itself;
- ``call_us``: the whole ``on_engine_cycle`` + ``on_reference`` of the cycle
  (with the core's bookkeeping), timed here.

Median, p99 and max of each, per policy. Goal: agent turnaround at
most 1 ms at p99; this is the part of it that is the agent's own computation.

    python bench/bench_agent_core.py [--cycles N] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import pathlib
import time
from dataclasses import asdict, dataclass

import numpy as np
from h2df_agent.agent_core import AgentCore, PolicyController, shipped_agents, shipped_policy
from h2df_agent.policy import load_policy
from h2df_plant.gru import DEFAULT_PLANT_DIR
from h2df_training.env import H2dfBatch, policy_env_config
from h2df_training.plant_cores import make_plant_core
from h2df_training.rollout import run_closed_loop
from timing import machine, write_result
from tqdm import tqdm


@dataclass
class BenchConfig:
    """What to measure."""

    cycles: int = 5_000
    """Cycles of the closed-loop episode fed to the core (the validation cycle's length)."""
    seed: int = 0
    """Seed of the episode's load reference and measurement noise."""


def figures(values_us: np.ndarray) -> dict:
    """Median, p99 and max of per-cycle times, microseconds."""
    return {"median": float(np.median(values_us)), "p99": float(np.percentile(values_us, 99)),
            "max": float(values_us.max())}


def measure(agent: str, config: BenchConfig) -> dict:
    """The per-cycle figures of the shipped policy ``agent`` over one recorded episode."""
    policy = load_policy(shipped_policy(agent))
    core, model = make_plant_core(DEFAULT_PLANT_DIR, 1, augment=True)
    batch = H2dfBatch(core, policy_env_config(policy, episode_cycles=config.cycles), model)
    rollout = run_closed_loop(policy.act, batch, [np.random.default_rng(config.seed)])
    measured = np.concatenate([rollout.start_measured, rollout.measured[0]])
    applied = np.concatenate([rollout.start_applied, rollout.applied[0]])
    request = batch.reference[0]   # request[k] is for cycle k + 1

    agent_core = AgentCore(PolicyController(policy))
    compute_us, call_us = np.empty(config.cycles), np.empty(config.cycles)
    for k in tqdm(range(config.cycles), desc=agent, unit="cycle", disable=None):
        start = time.perf_counter()
        agent_core.on_engine_cycle(k, measured[k], applied[k])
        candidate = agent_core.on_reference(k + 1, request[k])
        call_us[k] = 1e6 * (time.perf_counter() - start)
        compute_us[k] = candidate.compute_time_us
    return {"compute_time_us": figures(compute_us), "call_us": figures(call_us),
            "counters": agent_core.counters.as_dict()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=BenchConfig.cycles, help="cycles per policy")
    parser.add_argument("--json", type=pathlib.Path, help="write the figures here")
    args = parser.parse_args()
    config = BenchConfig(cycles=args.cycles)
    result = {"config": asdict(config), "agents": {}, "machine": machine()}
    for agent in shipped_agents():
        result["agents"][agent] = measure(agent, config)
        compute, call = result["agents"][agent]["compute_time_us"], result["agents"][agent]["call_us"]
        print(f"{agent}: compute_time_us median {compute['median']:.1f}, p99 {compute['p99']:.1f}, "
              f"max {compute['max']:.1f}; whole call median {call['median']:.1f}, p99 {call['p99']:.1f} us")
    write_result(result, args.json)


if __name__ == "__main__":
    main()
