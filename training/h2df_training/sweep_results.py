"""The results of a sweep: ``results.csv`` and ``summary.md`` (one row per trial, best first), the spread over seeds
of each other choice, and the plots (the metric against each varied field; learning curves grouped by config)."""

from __future__ import annotations

import csv
import json
import pathlib
import statistics
from dataclasses import dataclass

import matplotlib

from h2df_training.sweep_config import Sweep

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)

STATUS_ORDER = ("finished", "stopped early", "unfinished", "error")
"""How trials are ranked: scored ones first (by the metric), then the others."""


@dataclass
class TrialRecord:
    """One trial as the results show it."""

    trial_id: str
    status: str
    """One of :data:`STATUS_ORDER`: ``finished`` (trained and scored), ``stopped early`` (by ASHA),
    ``unfinished`` (cut off by an interruption) or ``error``."""
    values: dict
    """Varied field (dotted path) -> value."""
    scores: dict
    """Score name -> value (``None`` where there is none)."""
    curve: list[tuple[int, float]]
    """The learning curve: (environment steps, mean return of the evaluation episodes)."""
    run_dir: str
    error: str | None


def ranked(records: list[TrialRecord], sweep: Sweep) -> list[TrialRecord]:
    """``records`` best first: finished trials by the sweep's metric (those without a value last), then the
    trials stopped early by their last mean return, then the unfinished and the errored ones."""
    sign = 1.0 if sweep.mode == "min" else -1.0

    def key(record) -> tuple:
        value = record.scores.get(sweep.metric) if record.status == "finished" else None
        last_return = record.curve[-1][1] if record.curve else None
        return (STATUS_ORDER.index(record.status), value is None, sign * value if value is not None else 0.0,
                last_return is None, -(last_return or 0.0), record.trial_id)

    return sorted(records, key=key)


def text(value, short: bool = True) -> str:
    """A value as a table cell: numbers (to 4 significant digits if ``short``), lists as JSON, nothing as empty."""
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}" if short else repr(value)
    return json.dumps(value) if isinstance(value, (list, tuple, dict)) else str(value)


def config_label(values: dict, fields: list[str]) -> str:
    """The values of ``fields`` as ``field=value, ...`` (``all trials`` for none)."""
    return ", ".join(f"{field}={text(values[field])}" for field in fields) or "all trials"


def write_results(sweep_dir: pathlib.Path, sweep: Sweep, records: list[TrialRecord], interrupted: bool) -> None:
    """Write ``results.csv``, ``summary.md``, ``scores.png`` and ``learning_curves.png`` into ``sweep_dir``."""
    rows = ranked(records, sweep)
    fields = [d.path for d in sweep.dimensions]
    shown_scores = [sweep.metric, *(s for s in sweep.score_names if s != sweep.metric)]
    columns = ["rank", "trial", "status", *fields, *shown_scores, "run_dir", "error"]
    table = [[rank, r.trial_id, r.status, *(r.values[f] for f in fields), *(r.scores.get(s) for s in shown_scores),
              r.run_dir, r.error] for rank, r in enumerate(rows, 1)]
    with open(sweep_dir / "results.csv", "w", newline="") as out:
        writer = csv.writer(out)
        writer.writerow(columns)
        writer.writerows([[text(value, short=False) for value in row] for row in table])
    (sweep_dir / "summary.md").write_text(summary(sweep, rows, columns, table, interrupted))
    plot_scores(sweep_dir / "scores.png", sweep, rows)
    plot_learning_curves(sweep_dir / "learning_curves.png", sweep, rows)


def summary(sweep: Sweep, rows: list, columns: list[str], table: list[list], interrupted: bool) -> str:
    """``summary.md``: what was swept, the best trial, the table (without paths), the spread over seeds."""
    counts = ", ".join(f"{sum(r.status == s for r in rows)} {s}" for s in STATUS_ORDER)
    lines = [f"# Sweep {pathlib.Path(sweep.source).name}", "",
             f"{len(rows)} of {sweep.trial_count} trials ({counts}); "
             f"{'Optuna search' if sweep.search else 'grid'}, metric `{sweep.metric}` ({sweep.mode})"
             f"{', ASHA early stopping on the mean return' if sweep.early_stopping else ''}.", ""]
    if interrupted:
        lines += ["**Interrupted**: `h2df agent sweep --resume SWEEP_DIR` runs the trials still to run.", ""]
    best = rows[0] if rows and rows[0].status == "finished" else None
    if best is not None:
        fields = [d.path for d in sweep.dimensions]
        lines += [f"Best: trial `{best.trial_id}`, {sweep.metric} = {text(best.scores[sweep.metric])} with "
                  f"{config_label(best.values, fields)}; its run directory: `{best.run_dir}`.", ""]
    shown = columns[:-2]
    lines += ["| " + " | ".join(shown) + " |", "|" + "---|" * len(shown)]
    lines += ["| " + " | ".join(text(value) for value in row[:-2]) + " |" for row in table]
    lines += seed_spread(sweep, rows)
    errors = [r for r in rows if r.error]
    if errors:
        lines += ["", "Errors:", ""] + [f"- `{r.trial_id}`: {r.error}" for r in errors]
    return "\n".join(lines) + "\n"


def by_config(sweep: Sweep, rows: list) -> dict[str, list]:
    """The trials grouped by the values of the varied fields other than ``seed`` (label -> trials)."""
    others = [d.path for d in sweep.dimensions if d.path != "seed"]
    groups: dict[str, list] = {}
    for record in rows:
        groups.setdefault(config_label(record.values, others), []).append(record)
    return groups


def seed_spread(sweep: Sweep, rows: list) -> list[str]:
    """Lines of ``summary.md``: per config, the metric's mean, spread and range over seeds (when seeds vary)."""
    if "seed" not in [d.path for d in sweep.dimensions]:
        return []
    lines = ["", f"Spread over seeds of `{sweep.metric}` (finished trials):", "",
             "| config | seeds | mean | std | min | max |", "|---|---|---|---|---|---|"]
    for label, records in by_config(sweep, rows).items():
        scored = [(r.values["seed"], r.scores[sweep.metric]) for r in records
                  if r.status == "finished" and r.scores.get(sweep.metric) is not None]
        values = [v for _, v in scored]
        if not values:
            lines.append(f"| {label} | none finished | | | | |")
            continue
        spread = statistics.stdev(values) if len(values) > 1 else 0.0
        lines.append(f"| {label} | {', '.join(str(s) for s, _ in sorted(scored))} | {text(statistics.fmean(values))} "
                     f"| {text(spread)} | {text(min(values))} | {text(max(values))} |")
    return lines


def plot_scores(path: pathlib.Path, sweep: Sweep, rows: list) -> None:
    """The metric of each finished trial against each varied field (listed values side by side, ranges on their
    scale, log for ``loguniform``)."""
    scored = [r for r in rows if r.status == "finished" and r.scores.get(sweep.metric) is not None]
    figure, axes = plt.subplots(1, len(sweep.dimensions), figsize=(4.5 * len(sweep.dimensions), 3.8), squeeze=False)
    for ax, dimension in zip(axes[0], sweep.dimensions):
        metric = [r.scores[sweep.metric] for r in scored]
        if dimension.categorical:
            labels = [text(v) for v in dimension.values]
            ax.scatter([labels.index(text(r.values[dimension.path])) for r in scored], metric, alpha=0.7)
            ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=8)
            ax.set_xlim(-0.5, len(labels) - 0.5)
        else:
            ax.scatter([r.values[dimension.path] for r in scored], metric, alpha=0.7)
            if dimension.kind == "loguniform":
                ax.set_xscale("log")
        ax.set_xlabel(dimension.path)
        ax.set_ylabel(sweep.metric)
        ax.grid(alpha=0.3)
    figure.suptitle(f"{len(scored)} finished trials ({sweep.mode} is best)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_learning_curves(path: pathlib.Path, sweep: Sweep, rows: list) -> None:
    """Mean return against environment steps per config: the mean over its trials (seeds) at the steps they
    share, the band from the worst to the best."""
    figure, ax = plt.subplots(figsize=(8, 4.5))
    for label, records in by_config(sweep, rows).items():
        curves = [dict(r.curve) for r in records if r.curve]
        if not curves:
            continue
        steps = sorted(set.intersection(*(set(c) for c in curves)))
        if not steps:   # no evaluation point shared (trials stopped early at different steps): the longest
            curves, steps = [max(curves, key=len)], sorted(max(curves, key=len))
        returns = [[c[s] for s in steps] for c in curves]
        mean = [statistics.fmean(column) for column in zip(*returns)]
        line, = ax.plot(steps, mean, marker="o", ms=3, label=f"{label} ({len(curves)} trials)")
        ax.fill_between(steps, [min(c) for c in zip(*returns)], [max(c) for c in zip(*returns)],
                        color=line.get_color(), alpha=0.2)
    ax.set_yscale("symlog", linthresh=100.0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean return of the evaluation episodes")
    ax.set_title("learning curves by config: mean over trials, band from the worst to the best")
    if ax.lines:
        ax.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
