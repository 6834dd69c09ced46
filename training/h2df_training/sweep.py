"""``h2df agent sweep``: ``h2df agent train`` runs over the grid or the Optuna search of a sweep file, run as Ray Tune
trials (Ray embedded on this machine by default, one trial per core; or an existing Ray cluster), each validated on
the sweep's load cycles and scored, with ASHA stopping bad trials early on their learning curves.

A sweep directory, SWEEP_DIR::

    sweep.yaml            the sweep file as given
    sweep.json            the checked sweep (absolute paths) and its storage root: what --resume reads
    results.csv           one row per trial, best first: the varied fields and every score
    summary.md            the same as a table, the best trial, the spread over seeds of each other choice
    scores.png            the sweep's metric against each varied field
    learning_curves.png   mean return against environment steps, grouped by config (seeds together)
    trials/<id>/          each trial's `h2df agent train` run directory, validation/<reference>/ inside it
    logs/<id>.log         each trial's training output
    tune/                 Ray Tune's experiment state

With ``--storage ROOT``, ``trials/``, ``logs/`` and ``tune/`` lie in ``ROOT/<name of SWEEP_DIR>/`` instead: a
path that every worker of the cluster (and this machine) mounts.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import shutil
from collections.abc import Callable

from h2df_training.agent_train import POLICY_DIR, train_agent
from h2df_training.sweep_config import VALIDATION_SCORES, Sweep, sweep_from_json
from h2df_training.sweep_results import write_results
from h2df_training.validation import validate

SWEEP_FILE = "sweep.yaml"
STATE_FILE = "sweep.json"
TRIALS_DIR = "trials"
"""The trials' run directories inside the storage root, one per Tune trial id."""
LOGS_DIR = "logs"
"""Each trial's training output, ``<trial id>.log``, inside the storage root."""
TRIAL_FILE = "sweep_trial.json"
"""Written into a trial's run directory once it is scored: its values and result (a resumed sweep reports them
instead of training again)."""
VALIDATION_DIR = "validation"
"""Inside a trial's run directory: one ``h2df agent validate`` run per reference load cycle."""
OBJECT_STORE_BYTES = 200 * 1024 ** 2
"""Ray's object store on this machine: trials pass little through it (their settings and scores)."""


def storage_root(sweep_dir: pathlib.Path, storage: pathlib.Path | None) -> pathlib.Path:
    """Where the trials, their logs and Tune's state lie: ``SWEEP_DIR`` itself, or ``STORAGE/<its name>``."""
    return sweep_dir.resolve() if storage is None else storage.resolve() / sweep_dir.resolve().name


def create_sweep_dir(sweep: Sweep, sweep_file: pathlib.Path, sweep_dir: pathlib.Path, root: pathlib.Path) -> None:
    """Make ``sweep_dir`` with the sweep file and the checked sweep in it; ``FileExistsError`` if it (or the
    storage root) exists: a sweep is resumed (``--resume``), never overwritten."""
    for path in {sweep_dir.resolve(), root}:
        if path.exists():
            raise FileExistsError(f"{path} exists; resume its sweep with `h2df agent sweep --resume {sweep_dir}`, "
                                  "or choose another --out")
    sweep_dir.mkdir(parents=True)
    root.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(sweep_file, sweep_dir / SWEEP_FILE)
    (sweep_dir / STATE_FILE).write_text(json.dumps({"sweep": sweep.to_json(), "root": str(root)}, indent=2) + "\n")


def read_sweep_dir(sweep_dir: pathlib.Path) -> tuple[Sweep, pathlib.Path]:
    """The sweep of a sweep directory and its storage root; ``FileNotFoundError`` if it is none."""
    state = sweep_dir / STATE_FILE
    if not state.is_file():
        raise FileNotFoundError(f"{state} does not exist: {sweep_dir} is not a sweep directory of `h2df agent sweep`")
    data = json.loads(state.read_text())
    return sweep_from_json(data["sweep"]), pathlib.Path(data["root"])


def validation_scores(metrics: dict) -> dict:
    """The :data:`VALIDATION_SCORES` of a validation run's metrics."""
    scores = {name: metrics[name] for name in VALIDATION_SCORES if name != "doi_h2_travel"}
    scores["doi_h2_travel"] = metrics["actuator_travel"]["doi_h2"]["share_of_rate_limit"]
    return scores


def train_and_score(sweep: Sweep, values: dict, run_dir: pathlib.Path, log: pathlib.Path,
                    on_evaluation: Callable[[dict], None] | None = None) -> dict:
    """A trial's work: train with the sweep's settings and ``values`` into ``run_dir``, validate the policy on each
    of the sweep's load cycles, return the scores (:attr:`Sweep.score_names`); the output goes to ``log``."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w", buffering=1) as out, contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        metrics = train_agent(sweep.plant, sweep.train_config(values), run_dir, on_evaluation=on_evaluation)
        scores = {"final_mean_return": metrics["final_evaluation"]["mean_return"],
                  "best_mean_return": metrics["selected_evaluation"]["mean_return"],
                  "env_steps": metrics["env_steps"], "training_s": metrics["training_s"]}
        for name, reference in sweep.references.items():
            validated = validate(run_dir / POLICY_DIR, sweep.validation_plant or sweep.plant, reference,
                                 sweep.validation_config(), run_dir / VALIDATION_DIR / name, progress=False)
            scores.update({f"{name}_{score}": value for score, value in validation_scores(validated).items()})
    return scores


def start_ray(address: str | None) -> None:
    """Connect to the Ray cluster at ``address``, or start Ray embedded here: every core, no dashboard, its
    processes on loopback only (set before Ray is first imported: Ray reads it then). No usage reports."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    if address is None:
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"   # else Ray listens on every interface
    import ray

    if address is None:
        ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False,
                 object_store_memory=OBJECT_STORE_BYTES)
    else:
        ray.init(address=address, log_to_driver=False)


def run_sweep(sweep: Sweep, sweep_dir: pathlib.Path, root: pathlib.Path, address: str | None,
              resume: bool) -> dict:
    """Run (or resume) the sweep's trials on Ray and write its results into ``sweep_dir``; return the counts of
    trials per status, with ``interrupted`` true when some are still to run (``--resume`` goes on)."""
    start_ray(address)
    import ray

    from h2df_training import sweep_tune   # after start_ray: it imports Ray

    try:
        experiment = sweep_tune.tune_trials(sweep, root, resume)
        records = sweep_tune.trial_records(sweep, root, experiment)
    finally:
        ray.shutdown()
    counts = {status: sum(r.status == status for r in records)
              for status in ("finished", "stopped early", "error", "unfinished")}
    interrupted = counts["unfinished"] > 0 or len(records) < sweep.trial_count
    write_results(sweep_dir, sweep, records, interrupted)
    return {**counts, "trials": sweep.trial_count, "interrupted": interrupted}
