"""Fit metrics, the same everywhere (plant model, virtual engine, published model).

RMSE in physical units; RMSPE as the paper and the public code define it,
100 * RMSE / (max - min of the training targets); R^2.
"""

from __future__ import annotations

import numpy as np
from h2df_plant.signals import OUTPUTS


def fit_metrics(predicted: np.ndarray, measured: np.ndarray, train_range: np.ndarray) -> dict[str, dict[str, float]]:
    """Per output (IMEP, NOx, soot, MPRR): ``rmse``, ``rmspe`` (percent of ``train_range``), ``r2``, ``unit``.

    ``predicted`` and ``measured`` are (N, 4) in message units; ``train_range``
    is (4,), max - min of each training target.
    """
    predicted, measured = np.asarray(predicted, float), np.asarray(measured, float)
    if predicted.shape != measured.shape or predicted.ndim != 2 or predicted.shape[1] != len(OUTPUTS):
        raise ValueError(f"predicted {predicted.shape} and measured {measured.shape} must both be (N, {len(OUTPUTS)})")
    error = predicted - measured
    rmse = np.sqrt(np.mean(error ** 2, axis=0))
    total = np.sum((measured - measured.mean(axis=0)) ** 2, axis=0)
    r2 = 1.0 - np.sum(error ** 2, axis=0) / total
    return {
        o.name: {"rmse": float(rmse[i]), "rmspe": float(100.0 * rmse[i] / train_range[i]),
                 "r2": float(r2[i]), "unit": o.unit}
        for i, o in enumerate(OUTPUTS)
    }


def format_metrics(metrics: dict[str, dict[str, float]]) -> str:
    """A small table of ``fit_metrics`` for the terminal."""
    lines = [f"{'output':<8}{'RMSE':>12} {'unit':<12}{'RMSPE %':>9}{'R^2':>8}"]
    for name, m in metrics.items():
        lines.append(f"{name:<8}{m['rmse']:>12.4g} {m['unit']:<12}{m['rmspe']:>9.2f}{m['r2']:>8.3f}")
    return "\n".join(lines)
