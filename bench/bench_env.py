"""Throughput of the H2DF-v0 env on one core: one env (steps/s) and the batched VecEnv (env-steps/s).

Goals: at least 20,000 steps/s for one env, and at least 0.7 of the bare
GRU core's single-step rate measured in the same run (its limit: the env's
step is the plant core's step and the observation, reward and bookkeeping
around it); 100,000 env-steps/s batched (16 or more plants). Each figure is the best of a few repeats of
whole episodes (resets included), with constant actions, with and without
state augmentation. The process is pinned to one CPU with one BLAS/OpenMP
thread; torch is not involved. Prints the figures and, with ``--json OUT``,
writes them.

    python bench/bench_env.py [--plant PLANT_DIR] [--json OUT.json]

Without ``--plant`` it runs the shipped default plant artifact, else the
published MATLAB model (imported in memory), else random weights of the same
architecture (``bench_gru_core.default_plant``).
"""

from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import pathlib  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
from bench_gru_core import default_plant  # noqa: E402
from h2df_plant.gru import DEFAULT_PLANT_DIR, GruPlant, load_plant  # noqa: E402

from h2df_training.env import ENV_ID, H2dfEnv, H2dfVecEnv  # noqa: E402
from timing import best_seconds, machine, write_result  # noqa: E402

GOALS = {"single_steps_per_s": 20_000, "single_over_gru_core": 0.7, "batched_env_steps_per_s": 100_000}


@dataclass
class BenchConfig:
    """What to measure."""

    single_episodes: int = 2
    """Episodes of 625 steps per timed repeat of one env."""
    batch_sizes: tuple[int, ...] = (16, 64)
    """Plants stepped together in the batched measurements."""
    batch_episodes: int = 1
    """Episodes per timed repeat of a batch."""
    repeats: int = 15
    """Timed repeats, short ones; the best counts (the least disturbed by other load on the machine)."""


def single_rate(env: gymnasium.Env, episodes: int, repeats: int) -> float:
    """Steps/s of one env over whole episodes (each ``reset`` counted)."""
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    env.reset(seed=0)

    def run():
        steps = 0
        for _ in range(episodes):
            env.reset()
            truncated = False
            while not truncated:
                _, _, _, truncated, _ = env.step(action)
                steps += 1
        return steps

    steps = run()
    return steps / best_seconds(run, repeats)


def batched_rate(env: H2dfVecEnv, episodes: int, repeats: int) -> float:
    """Env-steps/s of a VecEnv (steps times engines) over whole episodes (auto-resets counted)."""
    actions = np.zeros((env.num_envs, *env.action_space.shape), dtype=np.float32)
    env.seed(0)
    env.reset()
    steps = episodes * env.config.episode_cycles

    def run():
        for _ in range(steps):
            env.step(actions)

    return steps * env.num_envs / best_seconds(run, repeats)


def gru_rate(plant: GruPlant, steps: int, repeats: int) -> float:
    """Steps/s of the bare GRU core, one plant fed back its own IMEP: the yardstick of the machine's speed now."""
    u = np.array([0.37, 1050.0, -2.0, 3.2])

    def run():
        h, imep = plant.initial_state(), 6.5
        for _ in range(steps):
            y, h = plant.step(u, imep, h)
            imep = y[0]

    return steps / best_seconds(run, repeats)


def measure(plant: GruPlant, config: BenchConfig) -> dict:
    """Every figure, with and without state augmentation, and the bare GRU core's for comparison."""
    results = {"gru_core_steps_per_s": gru_rate(plant, config.single_episodes * 625, config.repeats)}
    for augment in (True, False):
        key = "augmented" if augment else "not_augmented"
        figures = {
            "single_steps_per_s": single_rate(H2dfEnv(plant, augment=augment), config.single_episodes,
                                              config.repeats),
            "single_steps_per_s_gymnasium_make": single_rate(gymnasium.make(ENV_ID, plant=plant, augment=augment),
                                                             config.single_episodes, config.repeats),
        }
        for n in config.batch_sizes:
            figures[f"batched_{n}_env_steps_per_s"] = batched_rate(H2dfVecEnv(n, plant, augment=augment),
                                                                   config.batch_episodes, config.repeats)
        results[key] = figures
    default = results["augmented"]
    batched = [default[f"batched_{n}_env_steps_per_s"] for n in config.batch_sizes if n >= 16]
    results["single_over_gru_core"] = default["single_steps_per_s"] / results["gru_core_steps_per_s"]
    results["goals"] = GOALS
    results["goals_met"] = {
        "single_steps_per_s": bool(default["single_steps_per_s"] >= GOALS["single_steps_per_s"]),
        "single_over_gru_core": bool(results["single_over_gru_core"] >= GOALS["single_over_gru_core"]),
        "batched_env_steps_per_s": bool(batched and max(batched) >= GOALS["batched_env_steps_per_s"]),
    }
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", type=pathlib.Path, help="plant artifact directory (default: see above)")
    parser.add_argument("--json", type=pathlib.Path, help="write the figures here")
    args = parser.parse_args()
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    if args.plant or DEFAULT_PLANT_DIR.is_dir():
        path = args.plant or DEFAULT_PLANT_DIR
        plant, what = load_plant(path), str(path)
    else:
        plant, what = default_plant()
    config = BenchConfig()
    result = {"plant": what, "config": asdict(config), **measure(plant, config),
              "machine": machine(), "cpus_used": 1}
    print(f"{what}: bare GRU core {result['gru_core_steps_per_s']:,.0f} steps/s; one env (augmented) at "
          f"{result['single_over_gru_core']:.2f} of it")
    for key in ("augmented", "not_augmented"):
        figures = ", ".join(f"{name} {value:,.0f}" for name, value in result[key].items())
        print(f"{key}: {figures}")
    print(f"goals met: {result['goals_met']}")
    write_result(result, args.json)


if __name__ == "__main__":
    main()
