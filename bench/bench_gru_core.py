"""Throughput of the NumPy GRU plant core: single steps per second and batched steps of 64 plants.

Goals: at least 50,000 single steps/s, and 64 batched plants at
least 10x the single-step throughput per plant. The limit beside the single
steps: the same arithmetic (FC1-FC3, the GRU cell, FC4-FC6, weights of the same
sizes) written as one plain NumPy expression per step, timed the same way; the
ratio is the core's rate over the limit's. Prints the figures and, with
``--json OUT``, writes them.

    python bench/bench_gru_core.py [--plant PLANT_DIR] [--json OUT.json]

Without ``--plant`` it steps the published MATLAB model (imported in memory),
or random weights of the same architecture when the engine data is absent.
"""

from __future__ import annotations

import argparse
import pathlib
from dataclasses import asdict, dataclass

import numpy as np
from h2df_common.artifact import provenance
from h2df_plant.gru import DEFAULT_ARCHITECTURE, GruPlant, load_plant, plant_spec, weight_shapes
from h2df_common.signals import ACTUATOR_LOWER, ACTUATOR_UPPER

from h2df_training.data_files import MATLAB_MODELS, default_data_dir
from timing import best_seconds, machine, write_result


@dataclass
class BenchConfig:
    """What to measure."""

    single_steps: int = 50_000
    """Single steps per timed repeat."""
    batch_size: int = 64
    """Plants stepped together in the batched measurement."""
    batch_steps: int = 5_000
    """Batched steps per timed repeat."""
    repeats: int = 5
    """Timed repeats; the best counts (the least disturbed by other load on the machine)."""


def default_plant() -> tuple[GruPlant, str]:
    """The published 0271 model if the engine data is there, else random weights of its architecture."""
    model_dir = default_data_dir() / MATLAB_MODELS
    if model_dir.is_dir():
        from h2df_training.matlab_model import import_matlab_model

        return (GruPlant(*import_matlab_model(model_dir / "Par_2024_0008_0008_0271.mat",
                                              model_dir / "2024_480_to_507_GRU_normalized_post.mat")),
                "published model 0271")
    rng = np.random.default_rng(0)
    weights = {k: rng.normal(scale=0.3, size=s) for k, s in weight_shapes(DEFAULT_ARCHITECTURE).items()}
    spec = plant_spec(np.zeros(5), np.ones(5), np.zeros(4), np.ones(4), provenance({}, {}, 0))
    return GruPlant(weights, spec), "random weights"


def expression_step(architecture: dict):
    """The limit: one plant's step ``(x (5,), h) -> (y (4,), h_next)`` as plain NumPy expressions, random weights
    of ``architecture``'s sizes (scaled inputs and outputs: the core folds its scaling into its weights)."""
    rng = np.random.default_rng(1)
    w = {k: rng.normal(scale=0.3, size=shape) for k, shape in weight_shapes(architecture).items()}
    two = 2 * architecture["hidden_size"]

    def relu(x):
        return np.maximum(x, 0.0)

    def step(x, h):
        encoded = relu(w["fc3.weight"] @ relu(w["fc2.weight"] @ relu(w["fc1.weight"] @ x + w["fc1.bias"])
                                              + w["fc2.bias"]) + w["fc3.bias"])
        gi = w["gru.weight_ih_l0"] @ encoded + w["gru.bias_ih_l0"]
        gh = w["gru.weight_hh_l0"] @ h + w["gru.bias_hh_l0"]
        rz = 1.0 / (1.0 + np.exp(-(gi[:two] + gh[:two])))
        n = np.tanh(gi[two:] + rz[:two // 2] * gh[two:])
        h = n + rz[two // 2:] * (h - n)
        return w["fc6.weight"] @ relu(w["fc5.weight"] @ relu(w["fc4.weight"] @ h + w["fc4.bias"])
                                      + w["fc5.bias"]) + w["fc6.bias"], h

    return step


def measure(plant: GruPlant, config: BenchConfig) -> dict:
    """Steps/s of one plant fed back its own state, of ``batch_size`` plants stepped together, and of the limit
    (:func:`expression_step`) for one plant."""
    rng = np.random.default_rng(0)
    u = rng.uniform(ACTUATOR_LOWER, ACTUATOR_UPPER, size=(config.batch_size, 4))
    imep_prev = rng.uniform(3.0, 10.0, size=config.batch_size)

    def single():
        h = plant.initial_state()
        for _ in range(config.single_steps):
            _, h = plant.step(u[0], imep_prev[0], h)

    def batched():
        h = plant.initial_state(config.batch_size)
        for _ in range(config.batch_steps):
            _, h = plant.step(u, imep_prev, h)

    expression = expression_step(plant.architecture)

    # The limit's input is already scaled, as its first layer would see the core's (message units through random
    # weights overflow the gates' exp, and floating-point exceptions slow the arithmetic down).
    scaled_input = rng.standard_normal(plant.architecture["input_size"])

    def limit():
        h, x = plant.initial_state(), scaled_input
        for _ in range(config.single_steps):
            _, h = expression(x, h)

    single_rate = config.single_steps / best_seconds(single, config.repeats)
    batch_rate = config.batch_steps / best_seconds(batched, config.repeats)
    limit_rate = config.single_steps / best_seconds(limit, config.repeats)
    per_plant = batch_rate * config.batch_size
    return {
        "single_steps_per_s": single_rate,
        "limit_single_steps_per_s": limit_rate,
        "single_over_limit": single_rate / limit_rate,
        "batched_steps_per_s": batch_rate,
        "batched_plant_steps_per_s": per_plant,
        "batched_over_single": per_plant / single_rate,
        "goals": {"single_steps_per_s": 50_000, "batched_over_single": 10.0},
        "goals_met": bool(single_rate >= 50_000 and per_plant / single_rate >= 10.0),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", type=pathlib.Path, help="artifact directory (default: the published model)")
    parser.add_argument("--json", type=pathlib.Path, help="write the figures here")
    args = parser.parse_args()
    plant, what = (load_plant(args.plant), str(args.plant)) if args.plant else default_plant()
    config = BenchConfig()
    result = {"plant": what, "config": asdict(config), **measure(plant, config),
              "machine": machine()}
    print(f"{what}: {result['single_steps_per_s']:,.0f} single steps/s; {config.batch_size} plants batched: "
          f"{result['batched_steps_per_s']:,.0f} steps/s = {result['batched_plant_steps_per_s']:,.0f} plant-steps/s "
          f"({result['batched_over_single']:.1f}x single); goals met: {result['goals_met']}; the limit, one "
          f"expression: {result['limit_single_steps_per_s']:,.0f} steps/s, the core at "
          f"{result['single_over_limit']:.2f} of it")
    write_result(result, args.json)


if __name__ == "__main__":
    main()
