"""Overhead of ``h2df agent sweep`` over the same trials run one after another: a grid of short PPO trainings (one
per seed), each validated on the generated cycle and the bench-shaped one, as a sweep on Ray embedded here (one
trial per core), then the same trials one after another in one process (imports paid once: the strictest
baseline; each ``h2df agent train`` and ``h2df agent validate`` by hand would also pay its process start, measured
here as ``process_start_s``).

Goal: the sweep's wall time at most 10 % above the trials' one after another. The sweep's includes starting and
stopping Ray and writing its results. Both phases share the machine with whatever else runs on it: the load
average before and after each is recorded beside the figures.

    python bench/bench_sweep.py [--trials 16] [--timesteps 8192] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

from h2df_training.sweep import LOGS_DIR, train_and_score
from h2df_training.sweep_config import read_sweep
from timing import machine, write_result

GOAL_OVERHEAD = 0.10
"""The sweep's wall time may exceed the trials' one after another by at most this share."""


def sweep_file(folder: pathlib.Path, trials: int, timesteps: int) -> pathlib.Path:
    """A grid over ``trials`` seeds of PPO trainings of ``timesteps`` steps, scored on both load cycles."""
    path = folder / "bench_sweep.yaml"
    path.write_text(json.dumps({
        "train": {"algo": "ppo", "timesteps": timesteps, "eval_every": timesteps // 2, "eval_episodes": 2},
        "grid": {"seed": list(range(trials))},
        "metric": "bench_imep_rmse_bar", "mode": "min",
        "validation": {"config": {"n_cycles": 1000}}}, indent=2))
    return path


def timed_sweep(path: pathlib.Path, sweep_dir: pathlib.Path) -> dict:
    """``h2df agent sweep`` of ``path`` as a user runs it: its wall time and the trials' training times."""
    load_before, began = os.getloadavg()[0], time.perf_counter()
    subprocess.run([sys.executable, "-m", "h2df_training.cli", "agent", "sweep", "--config", str(path), "--out",
                    str(sweep_dir)], check=True, stdout=subprocess.DEVNULL)
    wall_s = time.perf_counter() - began
    with open(sweep_dir / "results.csv", newline="") as table:
        rows = list(csv.DictReader(table))
    if any(row["status"] != "finished" for row in rows):
        raise RuntimeError(f"not every trial of the sweep finished: see {sweep_dir / 'summary.md'}")
    return {"wall_s": wall_s, "training_s_sum": sum(float(row["training_s"]) for row in rows),
            "load_average_before": load_before, "load_average_after": os.getloadavg()[0]}


def timed_one_after_another(path: pathlib.Path, folder: pathlib.Path) -> dict:
    """The sweep's trials one after another in this process: their wall time and training times."""
    sweep = read_sweep(path)
    seeds = sweep.dimensions[0].values
    load_before, began, training_s = os.getloadavg()[0], time.perf_counter(), 0.0
    for seed in seeds:
        scores = train_and_score(sweep, {"seed": seed}, folder / f"seed_{seed}", folder / LOGS_DIR / f"{seed}.log")
        training_s += scores["training_s"]
        print(f"  seed {seed}: {time.perf_counter() - began:.0f} s so far", flush=True)
    return {"wall_s": time.perf_counter() - began, "training_s_sum": training_s,
            "load_average_before": load_before, "load_average_after": os.getloadavg()[0]}


def process_start_s() -> float:
    """Wall time of a fresh process importing what ``h2df agent train`` and ``validate`` import."""
    began = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import h2df_training.agent_train, h2df_training.validation"], check=True)
    return time.perf_counter() - began


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=16, help="trials (seeds) of the sweep")
    parser.add_argument("--timesteps", type=int, default=8192, help="environment steps per training")
    parser.add_argument("--json", type=pathlib.Path, help="write the figures here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as folder:
        folder = pathlib.Path(folder)
        path = sweep_file(folder, args.trials, args.timesteps)
        print(f"{args.trials} trials of {args.timesteps} steps as a sweep ...", flush=True)
        swept = timed_sweep(path, folder / "sweep")
        print(f"  {swept['wall_s']:.0f} s; the same trials one after another ...", flush=True)
        sequential = timed_one_after_another(path, folder / "one_after_another")
    overhead = swept["wall_s"] / sequential["wall_s"] - 1.0
    start_s = process_start_s()
    result = {"trials": args.trials, "timesteps": args.timesteps, "sweep": swept, "one_after_another": sequential,
              "overhead": overhead, "goal_overhead": GOAL_OVERHEAD, "goal_met": overhead <= GOAL_OVERHEAD,
              "process_start_s": start_s,
              "by_hand_wall_s_estimate": sequential["wall_s"] + 3 * args.trials * start_s,
              "machine": machine()}
    print(f"sweep {swept['wall_s']:.0f} s, one after another {sequential['wall_s']:.0f} s: overhead "
          f"{100 * overhead:+.1f} % (goal at most {100 * GOAL_OVERHEAD:.0f} %); by hand (3 commands a trial, "
          f"{start_s:.1f} s each to start) about {result['by_hand_wall_s_estimate']:.0f} s; load average "
          f"{swept['load_average_before']:.1f} to {sequential['load_average_after']:.1f}")
    write_result(result, args.json)


if __name__ == "__main__":
    main()
