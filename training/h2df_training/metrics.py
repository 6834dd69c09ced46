"""Metrics computed the same everywhere: model fits and closed-loop runs.

Fit metrics (plant model, virtual engine, published model): RMSE in physical
units; RMSPE as the paper and the public code define it, 100 * RMSE / (max -
min of the training targets); R^2. Closed-loop metrics (validation and the
report of any run's bag): tracking, overall and in steady state, in transients
and per load band, limits, emissions, fuel, actuator travel, shield activity.
"""

from __future__ import annotations

import numpy as np
from h2df_common.msgtypes import message_class
from h2df_common.signals import ACTUATOR_MAX_STEP, ACTUATORS, OUTPUT_HARD_LIMITS, OUTPUT_SOFT_LIMITS, OUTPUTS


def fit_metrics(predicted: np.ndarray, measured: np.ndarray, train_range: np.ndarray) -> dict[str, dict[str, float]]:
    """Per output (IMEP, NOx, soot, MPRR): ``rmse``, ``rmspe`` (percent of ``train_range``), ``r2``, ``unit``.

    ``predicted`` and ``measured`` are (N, 4) in message units; ``train_range``
    is (4,), max - min of each training target. A sample whose measured value
    is not finite (a sensor's dropout in a logged test) is left out of that
    output's figures; a prediction that is not finite is not (its figures are NaN).
    """
    predicted, measured = np.asarray(predicted, float), np.asarray(measured, float)
    if predicted.shape != measured.shape or predicted.ndim != 2 or predicted.shape[1] != len(OUTPUTS):
        raise ValueError(f"predicted {predicted.shape} and measured {measured.shape} must both be (N, {len(OUTPUTS)})")
    figures = {}
    for i, o in enumerate(OUTPUTS):
        measured_i = np.isfinite(measured[:, i])
        error, values = predicted[measured_i, i] - measured[measured_i, i], measured[measured_i, i]
        rmse = float(np.sqrt(np.mean(error ** 2)))
        r2 = float(1.0 - np.sum(error ** 2) / np.sum((values - values.mean()) ** 2))
        figures[o.name] = {"rmse": rmse, "rmspe": float(100.0 * rmse / train_range[i]), "r2": r2, "unit": o.unit}
    return figures


def finite_range(values: np.ndarray) -> np.ndarray:
    """Max - min of each column of ``values`` (N, m) over its finite entries: a logged test's training range."""
    values = np.where(np.isfinite(values), values, np.nan)
    return np.nanmax(values, axis=0) - np.nanmin(values, axis=0)


def format_metrics(metrics: dict[str, dict[str, float]]) -> str:
    """A small table of ``fit_metrics`` for the terminal."""
    lines = [f"{'output':<8}{'RMSE':>12} {'unit':<12}{'RMSPE %':>9}{'R^2':>8}"]
    for name, m in metrics.items():
        lines.append(f"{name:<8}{m['rmse']:>12.4g} {m['unit']:<12}{m['rmspe']:>9.2f}{m['r2']:>8.3f}")
    return "\n".join(lines)


SHIELD_BITS = {
    "cycles_clipped_to_bounds": "SHIELD_CLIPPED_BOUNDS",
    "cycles_rate_limited": "SHIELD_RATE_LIMITED",
    "cycles_predicted_violation_rejected": "SHIELD_PREDICTED_VIOLATION",
    "cycles_non_finite_rejected": "SHIELD_NON_FINITE",
    "cycles_late_rejected": "SHIELD_LATE",
    "cycles_stale_input": "SHIELD_STALE_INPUT",
    "cycles_forced": "SHIELD_FORCED",
}
"""Key in the metrics -> the ``Actuation.SHIELD_*`` bit it counts cycles of."""


STEADY_CYCLES = 20
"""A cycle is in steady state when the load request has not changed for this many cycles before it (it
included); every other tracked cycle is in a transient."""
LOAD_BANDS: tuple[tuple[str, float, float], ...] = (("below_4_5_bar", -np.inf, 4.5), ("4_5_to_7_bar", 4.5, 7.0),
                                                    ("above_7_bar", 7.0, np.inf))
"""The load bands of the tracking figures: name, lowest request (included), highest request (excluded) [bar]."""


def steady_cycles(reference: np.ndarray, hold: int = STEADY_CYCLES) -> np.ndarray:
    """(T,) bool: the cycles whose request equals that of each of the ``hold`` cycles before (a NaN breaks it)."""
    reference = np.asarray(reference, float)
    same = np.concatenate([[False], reference[1:] == reference[:-1]])
    run = np.zeros(len(reference), int)   # how many cycles in a row the request has been the same
    for t in range(1, len(reference)):
        run[t] = run[t - 1] + 1 if same[t] else 0
    return run >= hold


def rmse(error: np.ndarray) -> float | None:
    """Root mean square of ``error`` (``None`` when empty)."""
    return float(np.sqrt(np.mean(np.square(error)))) if np.size(error) else None


def tracking_metrics(reference: np.ndarray, imep: np.ndarray) -> dict:
    """IMEP RMSE [bar] over the tracked cycles, in steady state, in transients and per load band, and how many
    cycles each covers. ``reference`` (T,) is NaN where nothing was requested, ``imep`` (T,) where nothing was
    measured; a tracked cycle has both."""
    reference, imep = np.asarray(reference, float), np.asarray(imep, float)
    tracked = np.isfinite(reference) & np.isfinite(imep)
    steady = steady_cycles(reference) & tracked
    error = imep - reference
    bands = {name: tracked & (reference >= low) & (reference < high) for name, low, high in LOAD_BANDS}
    return {"imep_rmse_steady_bar": rmse(error[steady]), "imep_rmse_transient_bar": rmse(error[tracked & ~steady]),
            "steady_cycles": int(steady.sum()),
            "imep_rmse_by_band_bar": {name: rmse(error[mask]) for name, mask in bands.items()},
            "cycles_by_band": {name: int(mask.sum()) for name, mask in bands.items()}}


def actuator_travel(applied: np.ndarray) -> dict:
    """Per actuator: the mean absolute change per cycle (message units) and as a share of its rate limit."""
    change = np.abs(np.diff(np.asarray(applied, float), axis=0))
    mean = change.mean(axis=0) if len(change) else np.zeros(len(ACTUATORS))
    return {a.name: {"mean_abs_change_per_cycle": float(m), "unit": a.unit,
                     "share_of_rate_limit": float(m / step)}
            for a, m, step in zip(ACTUATORS, mean, ACTUATOR_MAX_STEP)}


def variability_floor(reference: np.ndarray, imep: np.ndarray, imep_mean_response: np.ndarray) -> dict:
    """The tracking a perfect controller would still see from the cycle-to-cycle variability alone.

    ``imep_mean_response`` (T,) is what the plant gives for the same actuation
    without its variability: a controller that put it exactly on the request
    would be left with ``imep - imep_mean_response``. Its RMSE overall, in
    steady state and per band, as :func:`tracking_metrics` gives them for the controller.
    """
    reference = np.asarray(reference, float)
    tracked = np.isfinite(reference)
    deviation = np.asarray(imep, float) - np.asarray(imep_mean_response, float)
    floor = tracking_metrics(reference, reference + deviation)
    return {"imep_rmse_bar": rmse(deviation[tracked]), "imep_rmse_steady_bar": floor["imep_rmse_steady_bar"],
            "imep_rmse_by_band_bar": floor["imep_rmse_by_band_bar"]}


def closed_loop_metrics(reference: np.ndarray, outputs: np.ndarray, applied: np.ndarray,
                        shield_flags: np.ndarray | None = None,
                        h2_energy_share_pct: np.ndarray | None = None) -> dict:
    """Tracking, output limits, emission means, fuel and shield activity of T closed-loop cycles.

    ``reference`` (T,) is the load request of each cycle [bar] (NaN where
    none was requested: tracking covers the other cycles), ``outputs``
    (T, 4) the outputs [IMEP, NOx, soot, MPRR] and ``applied`` (T, 4) the
    actuation applied, in message units; ``shield_flags`` (T,) the
    ``Actuation.SHIELD_*`` bits of each applied command and
    ``h2_energy_share_pct`` (T,) the hydrogen share where known (its mean
    covers the finite values; ``None`` when there are none). An output not
    measured in a cycle (NaN: a sensor's dropout in a replayed log) is left
    out of its figures, and the IMEP's cycle out of the tracking. Absent
    values are ``None``, so the result is JSON without NaN.
    """
    reference, outputs, applied = (np.asarray(a, float) for a in (reference, outputs, applied))
    tracked = np.isfinite(reference) & np.isfinite(outputs[:, 0])
    error = outputs[tracked, 0] - reference[tracked]
    limits = {}
    for i, o in enumerate(OUTPUTS):
        y = outputs[:, i]
        measured = y[np.isfinite(y)]
        above_hard, above_soft = int(np.count_nonzero(y > o.hard_limit)), int(np.count_nonzero(y > o.soft_limit))
        limits[o.name] = {"hard_limit": o.hard_limit, "soft_limit": o.soft_limit,
                          "max": float(measured.max()) if measured.size else None,
                          "mean": float(measured.mean()) if measured.size else None, "cycles_above_hard": above_hard,
                          "pct_above_hard": 100.0 * above_hard / len(y), "cycles_above_soft": above_soft,
                          "pct_above_soft": 100.0 * above_soft / len(y)}
    share = None if h2_energy_share_pct is None else np.asarray(h2_energy_share_pct, float)
    share = None if share is None or not np.isfinite(share).any() else float(np.nanmean(share))
    metrics = {
        "cycles": len(outputs),
        "tracked_cycles": int(tracked.sum()),
        "imep_rmse_bar": rmse(error),
        **tracking_metrics(reference, outputs[:, 0]),
        "imep_max_abs_error_bar": float(np.max(np.abs(error))) if error.size else None,
        "imep_mean_abs_error_bar": float(np.mean(np.abs(error))) if error.size else None,
        "cycles_above_any_hard_limit": int(np.count_nonzero(np.any(outputs > OUTPUT_HARD_LIMITS, axis=1))),
        "cycles_above_any_soft_limit": int(np.count_nonzero(np.any(outputs > OUTPUT_SOFT_LIMITS, axis=1))),
        "limits": limits,
        "nox_ppm_mean": limits["nox"]["mean"], "soot_mg_m3_mean": limits["soot"]["mean"],
        "mprr_bar_per_deg_mean": limits["mprr"]["mean"],
        "h2_energy_share_pct_mean": share,
        "fuel": {"doi_main_ms_mean": float(applied[:, 0].mean()), "doi_h2_ms_mean": float(applied[:, 3].mean())},
        "actuator_travel": actuator_travel(applied),
    }
    if shield_flags is not None:
        actuation = message_class("h2df_msgs/msg/Actuation")
        flags = np.asarray(shield_flags, np.uint32)
        metrics["shield"] = {key: int(np.count_nonzero(flags & getattr(actuation, bit)))
                             for key, bit in SHIELD_BITS.items()}
    return metrics


def percentile_summary(values) -> dict | None:
    """Median, 99th percentile and largest of ``values`` (``None`` when there are none)."""
    values = np.asarray(values, float)
    if values.size == 0:
        return None
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99)), "max": float(values.max())}
