"""``h2df agent sweep``: tiny sweeps run end to end on Ray embedded here, on loopback (a grid interrupted and resumed
without re-running its finished trial, an Optuna search with ASHA), the results table ranks and summarises trials,
and bad sweep files are refused, naming the field, before Ray starts."""

from __future__ import annotations

import csv
import json
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from h2df_training import cli, sweep
from h2df_training.sweep_config import read_sweep
from h2df_training.sweep_results import TrialRecord, ranked, write_results

TINY_TRAINING = {"timesteps": 2048, "n_envs": 2, "eval_every": 1024, "eval_episodes": 1, "checkpoint_every": 100_000,
                 "env": {"episode_cycles": 64}}
"""A training of a few seconds: 2,048 steps of 2 engines, evaluated on one short episode at 0, 1,024 and 2,048."""


@pytest.fixture
def short_bench_cycle(tmp_path) -> pathlib.Path:
    """A 300-cycle load cycle shaped like the bench's: holds at 5, 7 and 4 bar."""
    path = tmp_path / "bench_300.csv"
    path.write_text("imep_ref_bar\n" + "".join(f"{level:.1f}\n" for level in (5.0, 7.0, 4.0) for _ in range(100)))
    return path


def write_sweep(path: pathlib.Path, **sections) -> pathlib.Path:
    """A sweep file of ``sections`` (JSON, which is YAML 1.2 too)."""
    path.write_text(json.dumps(sections, indent=2))
    return path


def tiny_sweep(tmp_path: pathlib.Path, bench: pathlib.Path, **sections) -> pathlib.Path:
    """A sweep file of tiny trainings validated on 300 cycles of each load cycle, with ``sections`` added."""
    return write_sweep(tmp_path / "sweep.yaml", train=TINY_TRAINING, metric="bench_imep_rmse_bar",
                       validation={"references": {"generated": "generated", "bench": str(bench)},
                                   "config": {"n_cycles": 300}}, **sections)


def sweep_process(*arguments: str) -> subprocess.Popen:
    """``h2df agent sweep ARGUMENTS`` as a process of its own (as a user runs it; Ray stays out of pytest)."""
    return subprocess.Popen([sys.executable, "-m", "h2df_training.cli", "agent", "sweep", *arguments],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def results(sweep_dir: pathlib.Path) -> list[dict]:
    """The rows of ``results.csv``."""
    with open(sweep_dir / "results.csv", newline="") as table:
        return list(csv.DictReader(table))


@pytest.mark.slow
def test_an_interrupted_grid_resumes_without_rerunning_its_finished_trial(tmp_path, short_bench_cycle):
    sweep_file = tiny_sweep(tmp_path, short_bench_cycle, grid={"seed": [0, 1]},
                            early_stopping={"grace_steps": 2048}, resources={"max_concurrent_trials": 1})
    sweep_dir = tmp_path / "sweep"
    process = sweep_process("--config", str(sweep_file), "--out", str(sweep_dir))
    # the first trial is scored (a sweep that hangs instead is stopped by the suite's per-test timeout)
    while not list(sweep_dir.glob(f"{sweep.TRIALS_DIR}/*/{sweep.TRIAL_FILE}")):
        assert process.poll() is None, process.communicate()[0]
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)   # Ctrl-C while the second one trains
    output = process.communicate(timeout=120)[0]
    assert process.returncode == 130, output
    assert f"--resume {sweep_dir}" in output
    (first,) = results(sweep_dir)[:1]
    assert first["status"] == "finished" and first["seed"] == "0"
    assert "Interrupted" in (sweep_dir / "summary.md").read_text()
    first_run = pathlib.Path(first["run_dir"])
    trained_at = (first_run / "metrics.json").stat().st_mtime_ns

    resumed = sweep_process("--resume", str(sweep_dir))
    output = resumed.communicate(timeout=240)[0]
    assert resumed.returncode == 0, output
    rows = results(sweep_dir)
    assert [row["status"] for row in rows] == ["finished", "finished"]
    assert sorted(row["seed"] for row in rows) == ["0", "1"]
    assert (first_run / "metrics.json").stat().st_mtime_ns == trained_at   # not trained again
    scores = [float(row["bench_imep_rmse_bar"]) for row in rows]
    assert scores == sorted(scores) and all(score > 0 for score in scores)   # best (lowest) first
    for row in rows:
        run_dir = pathlib.Path(row["run_dir"])
        assert run_dir.parent == sweep_dir.resolve() / sweep.TRIALS_DIR
        for name in ("policy", "learning_curve.json", "metrics.json", "config.json",
                     "validation/generated/metrics.json", "validation/bench/metrics.json"):
            assert (run_dir / name).exists(), name
        assert json.loads((run_dir / "config.json").read_text())["seed"] == int(row["seed"])
        assert float(row["generated_cycles_above_any_hard_limit"]) >= 0 and float(row["bench_doi_h2_travel"]) >= 0
    summary = (sweep_dir / "summary.md").read_text()
    assert "Interrupted" not in summary and "Spread over seeds" in summary and "| all trials | 0, 1 |" in summary
    for plot in ("scores.png", "learning_curves.png"):
        assert (sweep_dir / plot).stat().st_size > 10_000


@pytest.mark.slow
def test_an_optuna_search_with_early_stopping_scores_its_trials_on_ray_on_loopback(tmp_path, short_bench_cycle,
                                                                                    monkeypatch):
    node_addresses, real_start_ray = [], sweep.start_ray

    def start_ray_and_look(address):
        real_start_ray(address)
        import ray

        node_addresses.append(ray.util.get_node_ip_address())

    monkeypatch.setattr(sweep, "start_ray", start_ray_and_look)
    sweep_file = tiny_sweep(
        tmp_path, short_bench_cycle, samples=2, early_stopping={"grace_steps": 1024},
        search={"learning_rate": {"loguniform": [1e-5, 1e-3]},
                "env.objective.c_change": {"choice": [[0.05, 0.01, 0.01, 0.05], [0.2, 0.01, 0.01, 0.2]]}})
    sweep_dir = tmp_path / "search"
    assert cli.main(["agent", "sweep", "--config", str(sweep_file), "--out", str(sweep_dir)]) == 0
    assert node_addresses == ["127.0.0.1"]   # Ray embedded here listens on loopback only
    rows = results(sweep_dir)
    assert len(rows) == 2 and rows[0]["status"] == "finished"
    assert {row["status"] for row in rows} <= {"finished", "stopped early"}
    for row in rows:
        assert 1e-5 <= float(row["learning_rate"]) <= 1e-3
        assert json.loads(row["env.objective.c_change"]) in ([0.05, 0.01, 0.01, 0.05], [0.2, 0.01, 0.01, 0.2])
    config = json.loads((pathlib.Path(rows[0]["run_dir"]) / "config.json").read_text())
    assert config["learning_rate"] == pytest.approx(float(rows[0]["learning_rate"]))
    assert config["env"]["objective"]["c_change"] == json.loads(rows[0]["env.objective.c_change"])


def record(trial_id: str, status: str, seed: int, score: float | None, curve=((0, -200.0), (1024, -150.0))):
    """A trial of a grid over seed and algo, as the results show it."""
    return TrialRecord(trial_id, status, {"seed": seed, "algo": "ppo" if seed < 2 else "td3"},
                       {"generated_imep_rmse_bar": score}, list(curve), f"/runs/{trial_id}", None)


def test_results_rank_scored_trials_first_and_show_the_spread_over_seeds(tmp_path):
    sweep_file = write_sweep(tmp_path / "s.yaml", grid={"seed": [0, 1, 2, 3], "algo": ["ppo", "td3"]},
                             metric="generated_imep_rmse_bar", validation={"references": {"generated": "generated"}})
    swept = read_sweep(sweep_file)
    records = [record("a", "stopped early", 0, None, [(0, -300.0)]), record("b", "finished", 1, 0.30),
               record("c", "finished", 0, 0.20), record("d", "error", 2, None), record("e", "finished", 3, 0.25)]
    assert [r.trial_id for r in ranked(records, swept)] == ["c", "e", "b", "a", "d"]
    write_results(tmp_path, swept, records, interrupted=False)
    rows = results(tmp_path)
    assert [row["trial"] for row in rows] == ["c", "e", "b", "a", "d"] and rows[0]["generated_imep_rmse_bar"] == "0.2"
    summary = (tmp_path / "summary.md").read_text()
    assert "Best: trial `c`" in summary
    assert "| algo=ppo | 0, 1 | 0.25 | 0.07071 | 0.2 | 0.3 |" in summary
    assert "| algo=td3 | 3 | 0.25 | 0 | 0.25 | 0.25 |" in summary


@pytest.mark.parametrize("sections, named", [
    ({"grid": {"env.objective.c_chnge": [[0.1, 0.1, 0.1, 0.1]]}}, "env.objective.c_chnge"),
    ({"grid": {"ppo.n_epochs.x": [1]}}, "ppo.n_epochs.x"),
    ({"grid": {"seed": []}}, "grid.seed: the search space is empty"),
    ({"search": {"learning_rate": {"loguniform": [1e-3, 1e-3]}}}, "search.learning_rate"),
    ({"search": {"env.observation": {"choice": []}}}, "search.env.observation: the search space is empty"),
    ({}, "the search space is empty"),
    ({"grid": {"algo": ["ppo", "sac"]}}, "algo = 'sac' is refused"),
    ({"grid": {"seed": [0]}, "metric": "generated_imep_rsme_bar"}, "metric 'generated_imep_rsme_bar' is not a score"),
    ({"grid": {"seed": [0]}, "train": {"ppo": {"n_epoch": 3}}}, "n_epoch"),
    ({"grid": {"seed": [0]}, "early_stoping": {"grace_steps": 1}}, "unknown section(s) early_stoping"),
    ({"grid": {"seed": [0]}, "search": {"learning_rate": {"uniform": [0.1, 0.2]}}}, "a grid or a search, not both"),
])
def test_a_bad_sweep_file_is_refused_naming_the_field_before_ray_starts(sections, named, tmp_path, capsys,
                                                                        monkeypatch):
    monkeypatch.setattr(sweep, "start_ray", lambda address: pytest.fail("Ray started for a bad sweep file"))
    sweep_file = write_sweep(tmp_path / "bad.yaml", **{"metric": "generated_imep_rmse_bar", **sections,
                                                       "validation": {"references": {"generated": "generated"}}})
    assert cli.main(["agent", "sweep", "--config", str(sweep_file), "--out", str(tmp_path / "out")]) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_resume_of_a_directory_that_is_no_sweep_says_so(tmp_path, capsys):
    assert cli.main(["agent", "sweep", "--resume", str(tmp_path)]) == 2
    assert "is not a sweep directory" in capsys.readouterr().err

