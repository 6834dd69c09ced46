"""Compute time per cycle of the GRU NMPC against the PPO policy, on the same plant, load cycle and machine.

Goal: policy evaluation at least 50 times faster than the NMPC solve
(the paper: 6 times), with the NMPC at its default formulation
(``h2df_agent.nmpc.NmpcConfig()``, the public H2DF NMPC's).

Both controllers run ``h2df agent validate``'s closed loop on the shipped GRU
plant over the first ``--cycles`` cycles of the generated validation load
cycle, which times every controller call (``compute_time_us``: the NMPC's
observer step and solve, the policy's ``act``). Beside them: the NMPC's
solver call alone, and the PPO agent's whole step (``bench_agent_core``: GRU
observer, observation, policy and the core's bookkeeping). The ratios divide
the NMPC's medians by the policy's. Prints the figures and, with
``--json OUT``, writes them.

    python bench/bench_nmpc.py [--cycles N] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import tempfile
from dataclasses import asdict, dataclass

import bench_agent_core
from h2df_agent.agent_core import shipped_policy
from h2df_agent.nmpc import NmpcConfig
from h2df_plant.gru import DEFAULT_PLANT_DIR
from h2df_training.validation import ValidationConfig, validate, validate_mpc
from timing import machine, write_result

GOAL_RATIO = 50.0
"""Goal: the NMPC's solve time over the policy's evaluation time (medians)."""


@dataclass
class BenchConfig:
    """What to measure."""

    cycles: int = 5_000
    """Cycles of the generated validation load cycle each controller runs (all of it by default)."""
    agent: str = "ppo"
    """The shipped policy compared with the NMPC."""


def quality(metrics: dict) -> dict:
    """The control figures of a validation run reported beside the times."""
    return {key: metrics[key] for key in ("imep_rmse_bar", "cycles_above_any_hard_limit", "nox_ppm_mean")}


def measure(config: BenchConfig) -> dict:
    """Both controllers' times per cycle, the ratios of the medians, the goal and the control figures beside them."""
    validation = ValidationConfig(n_cycles=config.cycles)
    with tempfile.TemporaryDirectory() as runs:
        nmpc = validate_mpc(DEFAULT_PLANT_DIR, "generated", validation, pathlib.Path(runs) / "mpc", NmpcConfig())
        policy = validate(shipped_policy(config.agent), DEFAULT_PLANT_DIR, "generated", validation,
                          pathlib.Path(runs) / config.agent)
    agent_step = bench_agent_core.measure(config.agent, bench_agent_core.BenchConfig(cycles=config.cycles))

    nmpc_step, nmpc_solve = nmpc["compute_time_us"], nmpc["mpc"]["solve_time_us"]
    policy_act, agent_call = policy["compute_time_us"], agent_step["call_us"]
    ratios = {"nmpc_solve_over_policy_act": nmpc_solve["median"] / policy_act["median"],
              "nmpc_step_over_policy_act": nmpc_step["median"] / policy_act["median"],
              "nmpc_step_over_agent_step": nmpc_step["median"] / agent_call["median"]}
    return {
        "config": asdict(config), "plant": str(DEFAULT_PLANT_DIR), "reference": "generated",
        "nmpc": {"formulation": dataclasses.asdict(NmpcConfig()), "step_us": nmpc_step, "solve_us": nmpc_solve,
                 "iterations_mean": nmpc["mpc"]["iterations_mean"], "statuses": nmpc["mpc"]["statuses"],
                 **quality(nmpc)},
        config.agent: {"act_us": policy_act, "agent_step_us": agent_call, **quality(policy)},
        "ratios_of_medians": ratios, "goal_ratio": GOAL_RATIO,
        "goal_met": bool(ratios["nmpc_solve_over_policy_act"] >= GOAL_RATIO),
        "machine": machine(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=BenchConfig.cycles, help="cycles per controller")
    parser.add_argument("--json", type=pathlib.Path, help="write the figures here")
    args = parser.parse_args()
    config = BenchConfig(cycles=args.cycles)
    result = measure(config)
    nmpc_step, nmpc_solve = result["nmpc"]["step_us"], result["nmpc"]["solve_us"]
    policy_act, agent_call = result[config.agent]["act_us"], result[config.agent]["agent_step_us"]
    ratios = result["ratios_of_medians"]
    for name, figures in (("NMPC step (observer + solve)", nmpc_step), ("NMPC solve", nmpc_solve),
                          (f"{config.agent} act", policy_act), (f"{config.agent} agent step", agent_call)):
        print(f"{name}: median {figures['median']:.1f} us, p99 {figures['p99']:.1f} us, max {figures['max']:.1f} us")
    print(f"NMPC solve / {config.agent} act: {ratios['nmpc_solve_over_policy_act']:.0f}x; NMPC step / agent step: "
          f"{ratios['nmpc_step_over_agent_step']:.0f}x (goal {GOAL_RATIO:.0f}x met: {result['goal_met']})")
    write_result(result, args.json)


if __name__ == "__main__":
    main()
