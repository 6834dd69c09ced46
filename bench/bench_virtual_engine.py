"""Virtual engine: stepping throughput, fidelity on Test_502's test part, and sensitivities against the data.

Throughput: single steps per second of one engine, and engine-steps per
second of batches (one process, one BLAS thread, best of a few repeats).
Fidelity (goal: RMSPE at most 8 % per output on the last 5 %): the
engine run open loop over the recorded actuation, variability off and on.
Sensitivities: least-squares slopes of the outputs on the actuation, fitted
to the measured data and to the engine's open-loop outputs over the same
actuation; and the engine's steady-state derivatives averaged over the
recorded operating points and at the base calibration. Prints a summary and,
with ``--json OUT``, writes everything.

    python bench/bench_virtual_engine.py [--params PARAMS.json] [--json OUT.json]
"""

from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402

import numpy as np  # noqa: E402
from h2df_common.signals import (  # noqa: E402
    ACTUATOR_FIELDS,
    ACTUATOR_LOWER,
    ACTUATOR_UPPER,
    BASE_CALIBRATION,
    OUTPUT_FIELDS,
)
from h2df_plant.virtual_engine import DEFAULT_PARAMS_FILE, VirtualEngine, VirtualEngineParams, open_loop  # noqa: E402

from h2df_training.data_files import FETCH_COMMAND, TEST_502, default_data_dir  # noqa: E402
from h2df_training.dataset import split_chronological  # noqa: E402
from h2df_training.engine_data import as_cycles, read_test_file  # noqa: E402
from h2df_training.engine_fit import (  # noqa: E402
    EVALUATION_METHOD,
    linear_sensitivities,
    local_sensitivities,
    run_open_loop,
)
from h2df_training.metrics import fit_metrics, format_metrics  # noqa: E402
from timing import best_seconds, machine, write_result  # noqa: E402


@dataclass
class BenchConfig:
    """What to measure."""

    single_steps: int = 5_000
    """Single steps per timed repeat."""
    batch_sizes: tuple[int, ...] = (64, 1024)
    """Engines stepped together in the batched measurements."""
    batch_steps: int = 200
    """Batched steps per timed repeat."""
    repeats: int = 5
    """Timed repeats; the best counts (the least disturbed by other load on the machine)."""


def throughput(params: VirtualEngineParams, config: BenchConfig) -> dict[str, float]:
    """Single steps/s and, per batch size, engine-steps/s, with random actuation inside the bounds."""
    rng = np.random.default_rng(0)
    engine = VirtualEngine(params)
    actuation = rng.uniform(ACTUATOR_LOWER, ACTUATOR_UPPER, size=(config.single_steps, 4))
    result = {"single_steps_per_s": config.single_steps / best_seconds(
        lambda: [engine.step(u) for u in actuation], config.repeats)}
    for size in config.batch_sizes:
        batch = VirtualEngine(params, batch_size=size)
        actuation = rng.uniform(ACTUATOR_LOWER, ACTUATOR_UPPER, size=(config.batch_steps, size, 4))
        seconds = best_seconds(lambda: [batch.step_batch(u) for u in actuation], config.repeats)
        result[f"batch_{size}_engine_steps_per_s"] = size * config.batch_steps / seconds
    return result


def _table(matrix: np.ndarray) -> dict[str, dict[str, float]]:
    return {o: {a: float(matrix[i, j]) for j, a in enumerate(ACTUATOR_FIELDS)} for i, o in enumerate(OUTPUT_FIELDS)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", type=pathlib.Path, default=DEFAULT_PARAMS_FILE, help="parameter file")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json", help="write the results here")
    args = parser.parse_args()
    params = VirtualEngineParams.load(args.params)
    config = BenchConfig()

    result = {"params": args.params.name, "config": asdict(config),
              "machine": machine(),
              "throughput": throughput(params, config)}
    print(json.dumps(result["throughput"], indent=2))

    data_file = default_data_dir() / TEST_502
    if data_file.is_file():
        aligned = read_test_file(data_file)
        cycles = as_cycles(aligned)
        train, val, test = split_chronological(cycles)
        start = len(train) + len(val)
        run = run_open_loop(params, cycles.actuation, start, len(cycles))
        train_range = np.ptp(train.outputs, axis=0)
        simulated, _ = open_loop(params, cycles.actuation)
        result["fidelity"] = {
            "data": data_file.name, "split": "test", "samples": len(test), "method": EVALUATION_METHOD,
            "deterministic": fit_metrics(run.deterministic, test.outputs, train_range),
            "with_variability": fit_metrics(run.with_variability, test.outputs, train_range),
            "h2_energy_share_rmse_pct": float(np.sqrt(np.mean(
                (run.h2_energy_share_pct[:-1] - aligned.h2_energy_share_pct[start + 1:]) ** 2))),
            "ca50_rmse_deg": float(np.sqrt(np.mean((run.ca50_deg - aligned.ca50_deg[start:]) ** 2))),
        }
        result["sensitivities"] = {
            "units": "output unit per actuator unit (ms, us, deg bTDC: a positive SOI slope is per degree advance)",
            "data_linear_fit": _table(linear_sensitivities(cycles.actuation, cycles.outputs)),
            "engine_linear_fit": _table(linear_sensitivities(cycles.actuation, simulated)),
            "engine_mean_local_derivative": _table(local_sensitivities(params, cycles.actuation)),
            "engine_at_base_calibration": _table(local_sensitivities(params, BASE_CALIBRATION[None, :])),
        }
        print(f"\nfidelity on {data_file.name}, test part, variability off:")
        print(format_metrics(result["fidelity"]["deterministic"]))
        print("\nslopes, data linear fit / engine linear fit / engine mean local derivative:")
        for output in OUTPUT_FIELDS:
            cells = [f"{a}: " + " / ".join(f"{result['sensitivities'][k][output][a]:.3g}" for k in
                                            ("data_linear_fit", "engine_linear_fit", "engine_mean_local_derivative"))
                     for a in ACTUATOR_FIELDS]
            print(f"  {output}: " + ";  ".join(cells))
    else:
        print(f"{data_file} not found: fidelity and sensitivities skipped (`{FETCH_COMMAND}` downloads it)")

    write_result(result, args.json)


if __name__ == "__main__":
    main()
