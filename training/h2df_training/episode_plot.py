"""The paper's validation figure of a closed-loop episode."""

from __future__ import annotations

import pathlib

import matplotlib
import numpy as np
from h2df_common import signals

from h2df_training.rollout import Rollout

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)


def plot_episode(path: pathlib.Path, rollout: Rollout, index: int = 0, title: str = "") -> None:
    """The paper's validation figure: reference and IMEP, the four actuators, NOx and MPRR with their limits."""
    time_s = (np.arange(rollout.cycles) + 1) * signals.CYCLE_TIME_S
    panels = 2 + len(signals.ACTUATORS) + 1
    figure, axes = plt.subplots(panels, 1, figsize=(12, 2.0 * panels), sharex=True)
    imep = signals.output("imep")
    axes[0].plot(time_s, rollout.reference[index], color="k", lw=1.0, ls="--", label="reference")
    axes[0].plot(time_s, rollout.outputs[index, :, 0], color="tab:blue", lw=0.8, label="IMEP")
    axes[0].set_ylabel(f"IMEP [{imep.unit}]")
    axes[0].legend(loc="upper right", ncol=2)
    for ax, i, a in zip(axes[1:], range(len(signals.ACTUATORS)), signals.ACTUATORS):
        ax.plot(time_s, rollout.applied[index, :, i], color="tab:green", lw=0.8)
        ax.axhline(a.lower, color="0.6", lw=0.6, ls=":")
        ax.axhline(a.upper, color="0.6", lw=0.6, ls=":")
        ax.set_ylabel(f"{a.name} [{a.unit}]")
    for ax, name in zip(axes[-2:], ("nox", "mprr")):
        o = signals.output(name)
        ax.plot(time_s, rollout.outputs[index, :, signals.OUTPUT_NAMES.index(name)], color="tab:purple", lw=0.8)
        ax.axhline(o.hard_limit, color="tab:red", lw=1.0, label="hard limit")
        ax.axhline(o.soft_limit, color="tab:orange", lw=1.0, ls="--", label="soft limit")
        ax.set_ylabel(f"{name} [{o.unit}]")
        ax.legend(loc="upper right", ncol=2)
    axes[-1].set_xlabel("time [s]")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
