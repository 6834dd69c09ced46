"""Learning curves of training runs as plots: one run's, and several runs' grouped by their design."""

from __future__ import annotations

import json
import pathlib

import matplotlib
import numpy as np

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)


def plot_learning_curve(path: pathlib.Path, curve: list[dict], random_return: float, selected: dict,
                        title: str) -> None:
    """Mean return of the evaluation episodes against environment steps, the random policy's as a line, and
    the ``selected`` (exported) evaluation marked."""
    steps = [p["env_steps"] for p in curve]
    figure, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, [p["mean_return"] for p in curve], marker="o", ms=3, label="deterministic policy")
    ax.fill_between(steps, [min(p["returns"]) for p in curve], [max(p["returns"]) for p in curve], alpha=0.2,
                    label="range over the episodes")
    ax.axhline(random_return, color="0.5", ls=":", label="random actions")
    ax.plot(selected["env_steps"], selected["mean_return"], "r*", ms=12, label="exported")
    ax.set_yscale("symlog", linthresh=100.0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean episode return")
    ax.set_title(title)
    ax.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_curves(run_dirs: list[pathlib.Path], path: pathlib.Path) -> dict:
    """Mean return against environment steps of several runs, grouped by algorithm, observation layout, action mode
    and state augmentation.

    Each group's line is the mean over its runs (seeds) at the evaluation
    points they share, the band their minimum to maximum. Returns the plotted
    figures per group.
    """
    groups: dict[str, list[dict]] = {}
    for run_dir in run_dirs:
        curve_file = pathlib.Path(run_dir) / "learning_curve.json"
        if not curve_file.is_file():
            raise FileNotFoundError(f"{curve_file} does not exist; pass run directories of `h2df agent train`")
        curve = json.loads(curve_file.read_text())
        label = (f"{curve['algorithm'].upper()} {curve.get('observation', 'paper')} observation, "
                 f"{curve.get('action', 'absolute')} actions, {'with' if curve['augment'] else 'without'} augmentation")
        groups.setdefault(label, []).append(curve)

    summary = {}
    figure, ax = plt.subplots(figsize=(8, 4.5))
    for label, curves in sorted(groups.items()):
        length = min(len(c["points"]) for c in curves)
        steps = np.array([p["env_steps"] for p in curves[0]["points"][:length]])
        returns = np.array([[p["mean_return"] for p in c["points"][:length]] for c in curves])
        line, = ax.plot(steps, returns.mean(axis=0), label=f"{label} ({len(curves)} seeds)")
        ax.fill_between(steps, returns.min(axis=0), returns.max(axis=0), color=line.get_color(), alpha=0.2)
        summary[label] = {"seeds": [c["seed"] for c in curves], "env_steps": steps.tolist(),
                          "mean_return": returns.mean(axis=0).tolist(), "min_return": returns.min(axis=0).tolist(),
                          "max_return": returns.max(axis=0).tolist()}
    random_returns = [c["random_policy"]["mean_return"] for cs in groups.values() for c in cs]
    ax.axhline(float(np.mean(random_returns)), color="0.5", ls=":", label="random actions")
    ax.set_yscale("symlog", linthresh=100.0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean return of the evaluation episodes")
    ax.set_title("sample efficiency: mean over seeds, band from the worst to the best seed")
    ax.legend()
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return summary
