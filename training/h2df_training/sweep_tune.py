"""The Ray Tune side of ``h2df agent sweep``: the trial (train, validate, score), the Tuner of a sweep (grid or
Optuna search, ASHA on the learning curve) and its trials read back as plain records.

Import this module only after :func:`h2df_training.sweep.start_ray`: importing Ray fixes how it picks its
addresses. Every trial reports each learning-curve point (``env_steps``, ``mean_return``; the scores ``None``)
and, once validated, its scores (``validated`` true); ASHA stops trials on the former, Optuna learns from the
latter.
"""

from __future__ import annotations

import json
import pathlib
import shutil

from ray import tune
from ray.tune.schedulers import ASHAScheduler
from ray.tune.search.optuna import OptunaSearch

from h2df_training.sweep import LOGS_DIR, TRIAL_FILE, TRIALS_DIR, train_and_score
from h2df_training.sweep_config import Sweep
from h2df_training.sweep_results import TrialRecord
from h2df_training.run_files import write_json

TUNE_DIR = "tune"
"""Ray Tune's experiment (its state: what ``--resume`` restores) inside the sweep's storage root."""


def run_trial(tune_config: dict, sweep: Sweep, root: str) -> None:
    """One trial: train with the sweep's settings and this trial's values, validate on each reference, report.

    A trial scored before an interruption reports its scores again without training; one cut off in the middle
    starts over in a fresh run directory.
    """
    root = pathlib.Path(root)
    trial_id = tune.get_context().get_trial_id()
    run_dir = root / TRIALS_DIR / trial_id
    if (run_dir / TRIAL_FILE).is_file():
        tune.report(json.loads((run_dir / TRIAL_FILE).read_text())["result"])
        return
    shutil.rmtree(run_dir, ignore_errors=True)
    values = sweep.values(tune_config)
    total_steps = sweep.train_config(values).total_timesteps
    pending = dict.fromkeys(sweep.score_names)

    def report_point(point: dict) -> None:
        if point["env_steps"] < total_steps:   # the last point comes with the scores (and is ASHA's end)
            tune.report({**pending, "env_steps": point["env_steps"], "mean_return": point["mean_return"],
                         "validated": False})

    scores = train_and_score(sweep, values, run_dir, root / LOGS_DIR / f"{trial_id}.log", report_point)
    result = {**scores, "mean_return": scores["final_mean_return"], "validated": True}
    write_json(run_dir / TRIAL_FILE, {"trial_id": trial_id, "values": values, "result": result})
    tune.report(result)


class FinalScoreOptunaSearch(OptunaSearch):
    """Optuna told each trial's final score only: the learning-curve results before it carry no score (ASHA,
    not Optuna, stops trials early), and a trial stopped before its score counts as pruned."""

    def on_trial_result(self, trial_id: str, result: dict) -> None:
        """Nothing: the intermediate results have no score for Optuna."""


def param_space(sweep: Sweep) -> dict:
    """Tune's search space of ``sweep``: categorical values as JSON text (lists stay one value), ranges as numbers."""
    space = {}
    for d in sweep.dimensions:
        if d.kind == "grid":
            space[d.path] = tune.grid_search([json.dumps(v) for v in d.values])
        elif d.kind == "choice":
            space[d.path] = tune.choice([json.dumps(v) for v in d.values])
        elif d.kind == "randint":
            space[d.path] = tune.randint(d.values[0], d.values[1] + 1)   # Tune's upper end is excluded
        else:
            space[d.path] = getattr(tune, d.kind)(*d.values)
    return space


def trial_dirname(trial) -> str:
    """Tune's folder of a trial: its id, as its run directory's name."""
    return trial.trial_id


def trainable(sweep: Sweep, root: pathlib.Path):
    """:func:`run_trial` for ``sweep``, with its CPUs per trial."""
    return tune.with_resources(tune.with_parameters(run_trial, sweep=sweep, root=str(root)),
                               {"cpu": sweep.cpus_per_trial})


def new_tuner(sweep: Sweep, root: pathlib.Path) -> tune.Tuner:
    """The Tuner of ``sweep`` with its experiment in ``root``/tune."""
    stopping = sweep.early_stopping
    scheduler = None if stopping is None else ASHAScheduler(
        time_attr="env_steps", metric="mean_return", mode="max", max_t=stopping.max_steps,
        grace_period=stopping.grace_steps, reduction_factor=stopping.reduction_factor)
    searcher = FinalScoreOptunaSearch(metric=sweep.metric, mode=sweep.mode, seed=0) if sweep.search else None
    return tune.Tuner(
        trainable(sweep, root), param_space=param_space(sweep),
        tune_config=tune.TuneConfig(search_alg=searcher, scheduler=scheduler,
                                    num_samples=sweep.samples if sweep.search else 1,
                                    max_concurrent_trials=sweep.max_concurrent_trials,
                                    trial_dirname_creator=trial_dirname, reuse_actors=True),
        run_config=tune.RunConfig(name=TUNE_DIR, storage_path=str(root), verbose=1))


def tune_trials(sweep: Sweep, root: pathlib.Path, resume: bool) -> str:
    """Run the sweep's trials (after an interruption: those not finished, errored ones again); return the
    experiment's path. ``FileNotFoundError`` when there is nothing to resume."""
    experiment = root / TUNE_DIR
    if not resume:
        return new_tuner(sweep, root).fit().experiment_path
    if not tune.Tuner.can_restore(str(experiment)):
        raise FileNotFoundError(f"{experiment} holds no Ray Tune state to resume (the sweep stopped before its "
                                "first trial was recorded): remove the sweep directory and start the sweep again")
    tuner = tune.Tuner.restore(str(experiment), trainable(sweep, root), resume_unfinished=True, restart_errored=True)
    return tuner.fit().experiment_path


def trial_records(sweep: Sweep, root: pathlib.Path, experiment_path: str) -> list[TrialRecord]:
    """Every trial of the experiment at ``experiment_path``, as Tune recorded it."""
    analysis = tune.ExperimentAnalysis(experiment_path)
    records = []
    for trial in analysis.trials:
        last = trial.last_result or {}
        run_dir = root / TRIALS_DIR / trial.trial_id
        if trial.status == "ERROR":
            status = "error"
        elif last.get("validated"):
            status = "finished"
        else:
            status = "stopped early" if trial.status == "TERMINATED" else "unfinished"
        error = trial.get_error() if status == "error" else None
        records.append(TrialRecord(
            trial.trial_id, status, sweep.values(trial.config), {name: last.get(name) for name in sweep.score_names},
            learning_curve(run_dir, analysis.trial_dataframes.get(trial.trial_id)), str(run_dir),
            str(error).strip().splitlines()[-1] if error else None))
    return records


def learning_curve(run_dir: pathlib.Path, reported) -> list[tuple[int, float]]:
    """The run directory's learning curve when training finished, else the points the trial reported."""
    curve_file = run_dir / "learning_curve.json"
    if curve_file.is_file():
        return [(p["env_steps"], p["mean_return"]) for p in json.loads(curve_file.read_text())["points"]]
    if reported is None or "env_steps" not in reported:
        return []
    points = {int(steps): float(value) for steps, value, validated
              in zip(reported["env_steps"], reported["mean_return"], reported["validated"]) if not validated}
    return sorted(points.items())
