"""Fitting the virtual engine's parameters to a logged test (Test_502) by least squares.

The fit runs the engine open loop over the recorded actuation
(:func:`h2df_plant.virtual_engine.open_loop`, noise off) and compares it with
the measurements of the training part (the first 80 %, the project's
chronological split, ``dataset.split_chronological``). Each stage fits the
parameters of one part of the model with the others held
(``scipy.optimize.least_squares``, bounded):

1. fuel map: injector dead times and the hydrogen flow, against the logged
   hydrogen energy share (the bench ECU's own calculation);
2. efficiency: injector flows, the main injector's flow map, hydrogen
   combustion and the indicated efficiency, against IMEP, using the measured
   CA50 for the phasing;
3. phasing: ignition delays and burn centres against the measured CA50;
4. knock: the threshold is set so that a given fraction of the training
   cycles burns abnormally (Test_502 holds too few abnormal cycles to fit
   the escalation: least squares puts its gain at zero, so the gain is an
   assumption of :class:`VirtualEngineParams`); set again after stage 8;
5. MPRR: premixed pressure rise and motored floor;
6. NOx: flame temperature proxy, thermal state and sensor, for each
   candidate transport delay;
7. soot: formation terms and sensor, for each candidate delay;
8. joint: all of 2, 3 and 5 to 7 together, against all four outputs (and,
   weighted less, the share and CA50);
9. variability: standard deviation and lag-one autocorrelation of
   ``log(measured / simulated)`` per output.

Residuals are divided by the range of the training targets, so each output
weighs as it counts in the RMSPE.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import matplotlib
import numpy as np
from h2df_common.signals import ACTUATORS, BASE_CALIBRATION, OUTPUTS
from h2df_plant.virtual_engine import VirtualEngine, VirtualEngineParams, fuel_energy, open_loop, steady_state
from scipy.optimize import least_squares
from tqdm import tqdm

from h2df_training.dataset import split_chronological
from h2df_training.engine_data import AlignedCycles, as_cycles
from h2df_training.metrics import finite_range

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_engine`."""

    nox_delays: tuple[int, ...] = (3, 4, 5)
    """Candidate exhaust transport delays to the NOx sensor [cycles]; the best on the training part is kept."""
    soot_delays: tuple[int, ...] = (2, 3, 4)
    """Candidate delays to the soot sensor [cycles]."""
    auxiliary_weight: float = 0.25
    """Weight of the hydrogen share and CA50 residuals relative to an output's: they anchor the fuel and phasing
    model, but carry scatter that no cycle-level model explains."""
    abnormal_fraction: float = 0.005
    """Fraction of the training cycles that the knock threshold makes abnormal (in Test_502, 0.5 % of the cycles
    exceed the soft MPRR limit of 12 bar/deg)."""
    max_evaluations: int = 100
    """Largest number of model evaluations per least-squares stage (scipy's ``max_nfev``)."""
    joint_refinement: bool = True
    """Whether to run stage 8 (all parameters together; the slowest stage)."""


@dataclass(frozen=True)
class _Stage:
    """One least-squares problem: the parameters it moves, with bounds, and the residuals it sees."""

    fields: dict[str, tuple[float, float]]
    """Parameter name -> (lower, upper) bound (a tuple-valued parameter gets it per element)."""
    residuals: tuple[str, ...]
    """Residual groups: ``imep``, ``nox``, ``soot``, ``mprr``, ``share``, ``ca50``."""
    measured_ca50: bool = False
    """Whether the model runs with the measured CA50 instead of its own."""


FUEL_MAP = _Stage({
    "diesel_dead_time_ms": (0.0, 0.16), "h2_flow_mg_per_ms": (0.1, 50.0), "h2_dead_time_ms": (0.0, 1.4),
}, ("share",))

EFFICIENCY = _Stage({
    "diesel_flow_mg_per_ms": (5.0, 500.0), "h2_flow_mg_per_ms": (0.1, 50.0), "main_injector_slopes": (0.05, 5.0),
    "h2_combustion_efficiency": (0.05, 1.0), "h2_ignition_energy_j": (1.0, 1e4),
    "h2_ignition_p2m_sensitivity": (-5.0, 5.0), "efficiency_optimal_ca50_deg": (-30.0, 30.0),
    "efficiency_width_deg": (5.0, 300.0), "efficiency_load_sensitivity": (0.0, 0.5),
}, ("imep", "share"), measured_ca50=True)

PHASING = _Stage({
    "pilot_ignition_delay_deg": (0.05, 50.0), "ignition_delay_temperature_sensitivity": (0.0, 100.0),
    "ignition_delay_wall_sensitivity": (0.0, 2.0), "main_ignition_delay_deg": (0.05, 50.0),
    "start_of_combustion_smoothing_deg": (0.1, 20.0), "premixed_burn_deg": (0.0, 60.0),
    "premixed_burn_h2_exponent": (0.0, 5.0), "main_burn_deg": (-30.0, 60.0), "burn_per_injection_deg": (0.0, 5.0),
}, ("ca50",))

MPRR = _Stage({
    "mprr_motored_bar_per_deg": (1.4, 1.6), "mprr_gain_bar_per_deg": (0.01, 100.0),
    "mprr_premixed_exponent": (0.1, 5.0), "mprr_phasing_width_deg": (1.0, 100.0),
    "mprr_smooth_max_exponent": (2.0, 20.0),
}, ("mprr",))

NOX = _Stage({
    "nox_ref_ppm": (1.0, 1e4), "flame_temperature_load_k": (0.0, 2000.0),
    "flame_temperature_share_k_per_pct": (-20.0, 20.0), "flame_temperature_phasing_k_per_deg": (0.0, 200.0),
    "thermal_fraction_of_load": (0.0, 1.0), "nox_sensor_time_constant_cycles": (0.0, 30.0),
    "thermal_time_constant_cycles": (5.0, 60.0),
}, ("nox",))

SOOT = _Stage({
    "soot_ref_mg_m3": (1e-3, 10.0), "soot_main_diesel_exponent": (0.0, 10.0),
    "soot_phasing_per_deg": (0.0, 1.0), "soot_share_per_pct": (-0.2, 0.2), "soot_wall_sensitivity": (-10.0, 10.0),
    "soot_sensor_time_constant_cycles": (0.0, 100.0),
}, ("soot",))

JOINT = _Stage({**EFFICIENCY.fields, **PHASING.fields, **MPRR.fields, **NOX.fields, **SOOT.fields},
               ("imep", "nox", "soot", "mprr", "share", "ca50"))

OUTPUT_RESIDUALS = ("imep", "nox", "soot", "mprr")


def _vector(params: VirtualEngineParams, stage: _Stage) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stage's parameters as a vector (clipped into its bounds), with lower and upper bounds."""
    values, lower, upper = [], [], []
    for name, (lo, hi) in stage.fields.items():
        value = np.atleast_1d(np.asarray(getattr(params, name), dtype=float))
        values.append(np.clip(value, lo, hi))
        lower.append(np.full(value.shape, lo))
        upper.append(np.full(value.shape, hi))
    return np.concatenate(values), np.concatenate(lower), np.concatenate(upper)


def _with_vector(params: VirtualEngineParams, stage: _Stage, x: np.ndarray) -> VirtualEngineParams:
    """``params`` with the stage's parameters taken from the vector ``x``."""
    changes, at = {}, 0
    for name in stage.fields:
        current = getattr(params, name)
        if isinstance(current, tuple):
            changes[name] = tuple(float(v) for v in x[at:at + len(current)])
            at += len(current)
        else:
            changes[name] = float(x[at])
            at += 1
    return dataclasses.replace(params, **changes)


class _TrainingPart:
    """The training part of a logged test and the scaled residuals the stages draw on."""

    def __init__(self, aligned: AlignedCycles, config: FitConfig) -> None:
        n = len(split_chronological(as_cycles(aligned))[0])
        self.actuation = aligned.actuation[:n]
        unactuated = np.flatnonzero(~np.isfinite(self.actuation).all(axis=1))
        if unactuated.size:
            raise ValueError(f"row {aligned.row[unactuated[0]]} of the logged test (and {unactuated.size - 1} more "
                             "of its training part) has an actuation that is not a number; the virtual engine is "
                             "fitted open loop over every commanded actuation: use a test without such rows")
        self.measured = aligned.outputs[:n]
        self.scale = finite_range(self.measured)
        self.share = aligned.h2_energy_share_pct[:n]
        self.ca50 = aligned.ca50_deg[:n]
        for name, values in (("hydrogen share (mabx_H2_Energy_Percent)", self.share),
                             ("CA50 (fpga_lastCycle_agMFB50)", self.ca50)):
            if not np.isfinite(values).any():
                raise ValueError(f"the logged test has no {name} in its training part; the virtual engine is "
                                 "fitted to it too: use a test that logs it")
        self.auxiliary_scale = config.auxiliary_weight / finite_range(np.column_stack([self.share, self.ca50]))

    def residuals(self, params: VirtualEngineParams, stage: _Stage) -> np.ndarray:
        """The stage's scaled residuals, concatenated: zero where nothing was measured (a sensor's dropout), a
        large value where the engine's output is not finite."""
        simulated, c = open_loop(params, self.actuation, self.ca50 if stage.measured_ca50 else None)
        parts = []
        for group in stage.residuals:
            if group in OUTPUT_RESIDUALS:
                j = OUTPUT_RESIDUALS.index(group)
                measured = self.measured[:, j]
                residual = (simulated[:, j] - measured) / self.scale[j]
            elif group == "share":
                measured = self.share
                residual = (c.h2_energy_share_pct[:len(measured)] - measured) * self.auxiliary_scale[0]
            else:
                measured = self.ca50
                residual = (c.ca50_deg - measured) * self.auxiliary_scale[1]
            parts.append(np.where(np.isfinite(measured), residual, 0.0))
        residual = np.concatenate(parts)
        return np.where(np.isfinite(residual), residual, 1e3)

    def solve(self, params: VirtualEngineParams, stage: _Stage, max_evaluations: int
              ) -> tuple[VirtualEngineParams, float]:
        """The stage's parameters fitted; with the root-mean-square scaled residual."""
        x0, lower, upper = _vector(params, stage)
        result = least_squares(lambda x: self.residuals(_with_vector(params, stage, x), stage), x0,
                               bounds=(lower, upper), x_scale="jac", max_nfev=max_evaluations)
        return _with_vector(params, stage, result.x), float(np.sqrt(np.mean(result.fun ** 2)))

    def best_delay(self, params: VirtualEngineParams, stage: _Stage, delay_field: str, delays: Sequence[int],
                   max_evaluations: int) -> tuple[VirtualEngineParams, float]:
        """The stage fitted for each candidate sensor delay; the best of them."""
        fits = [self.solve(dataclasses.replace(params, **{delay_field: d}), stage, max_evaluations) for d in delays]
        return min(fits, key=lambda fit: fit[1])

    def knock(self, params: VirtualEngineParams, abnormal_fraction: float) -> tuple[VirtualEngineParams, float]:
        """The knock threshold at the ``1 - abnormal_fraction`` quantile of the knock margin; with the RMS scaled
        MPRR residual."""
        _, c = open_loop(dataclasses.replace(params, knock_threshold=0.0), self.actuation)
        threshold = float(np.quantile(c.knock_margin, 1.0 - abnormal_fraction))
        params = dataclasses.replace(params, knock_threshold=threshold)
        residual = self.residuals(params, MPRR)
        return params, float(np.sqrt(np.mean(residual ** 2)))


def with_reference_energy(params: VirtualEngineParams) -> VirtualEngineParams:
    """``params`` with ``reference_fuel_energy_j`` set to the fuel energy of ``signals.BASE_CALIBRATION``."""
    return dataclasses.replace(params, reference_fuel_energy_j=float(sum(fuel_energy(params, BASE_CALIBRATION))))


def variability(params: VirtualEngineParams, actuation: np.ndarray, measured: np.ndarray
                ) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Standard deviation and lag-one autocorrelation of ``log(measured / simulated)`` per output.

    Measured values below 1 % of their median (soot reads zero at times) are
    raised to it, so that the log stays finite; values not measured (not
    finite) are left out, and so are the pairs of cycles they are in.
    """
    simulated, _ = open_loop(params, actuation)
    floor = 0.01 * np.nanmedian(measured, axis=0)
    log_ratio = np.log(np.maximum(measured, floor) / simulated)   # NaN where nothing was measured
    log_ratio -= np.nanmean(log_ratio, axis=0)
    std = np.nanstd(log_ratio, axis=0)
    autocorrelation = np.nansum(log_ratio[1:] * log_ratio[:-1], axis=0) / np.nansum(log_ratio ** 2, axis=0)
    return tuple(float(s) for s in std), tuple(float(np.clip(a, -0.99, 0.99)) for a in autocorrelation)


def fit_engine(aligned: AlignedCycles, config: FitConfig = FitConfig(), start: VirtualEngineParams | None = None,
               progress: bool = False) -> tuple[VirtualEngineParams, dict[str, float]]:
    """Parameters fitted to the training part of a logged test, and each stage's RMS scaled residual.

    ``start`` holds the assumptions (geometry, fuel properties, knock margin
    and escalation) and the starting point (default: the defaults of
    :class:`VirtualEngineParams`). ``progress`` shows a progress bar.
    """
    data = _TrainingPart(aligned, config)
    max_evaluations = config.max_evaluations
    stages: list[tuple[str, Callable[[VirtualEngineParams], tuple[VirtualEngineParams, float]]]] = [
        ("fuel map", lambda p: data.solve(p, FUEL_MAP, max_evaluations)),
        ("efficiency", lambda p: data.solve(p, EFFICIENCY, max_evaluations)),
        ("phasing", lambda p: data.solve(p, PHASING, max_evaluations)),
        ("knock", lambda p: data.knock(p, config.abnormal_fraction)),
        ("MPRR", lambda p: data.solve(p, MPRR, max_evaluations)),
        ("NOx", lambda p: data.best_delay(p, NOX, "nox_delay_cycles", config.nox_delays, max_evaluations)),
        ("soot", lambda p: data.best_delay(p, SOOT, "soot_delay_cycles", config.soot_delays, max_evaluations)),
    ]
    if config.joint_refinement:
        stages.append(("joint", lambda p: data.solve(p, JOINT, max_evaluations)))
        stages.append(("knock after joint", lambda p: data.knock(p, config.abnormal_fraction)))

    params = with_reference_energy(start or VirtualEngineParams())
    report: dict[str, float] = {}
    with tqdm(stages, desc="engine fit", unit="stage", disable=None if progress else True) as bar:
        for name, run in bar:
            bar.set_postfix_str(name)
            params, report[name] = run(params)
            if name == "efficiency":   # the fuel energy changed: re-centre the load terms
                params = with_reference_energy(params)
    std, autocorrelation = variability(params, data.actuation, data.measured)
    params = dataclasses.replace(params, variability_rel=std, variability_autocorrelation=autocorrelation)
    return params, report


EVALUATION_METHOD = ("open loop over the recorded actuation: the engine starts settled at the actuation "
                     "`warmup` cycles before the split, steps through them unscored, then through the split; "
                     "deterministic = variability off (the mean response), with_variability = seeded noise on")


@dataclass(frozen=True)
class Evaluation:
    """The virtual engine run over one split of a recording."""

    deterministic: np.ndarray
    """(N, 4) outputs with the variability off."""
    with_variability: np.ndarray
    """(N, 4) outputs with seeded variability."""
    h2_energy_share_pct: np.ndarray
    """(N,) the engine's hydrogen share (variability off)."""
    ca50_deg: np.ndarray
    """(N,) the engine's CA50 (variability off)."""


def run_open_loop(params: VirtualEngineParams, actuation: np.ndarray, start: int, stop: int, warmup: int = 200,
                  seed: int = 0) -> Evaluation:
    """Step a :class:`VirtualEngine` through ``actuation[start - warmup:stop]``; the results of ``start:stop``."""
    first = max(start - warmup, 0)
    runs = []
    for run_params in (dataclasses.replace(params, variability_scale=0.0), params):
        engine = VirtualEngine(run_params, seed=seed)
        engine.reset(actuation=actuation[first])
        runs.append([engine.step(u) for u in actuation[first:stop]][start - first:])
    return Evaluation(deterministic=np.array([s.outputs for s in runs[0]]),
                      with_variability=np.array([s.outputs for s in runs[1]]),
                      h2_energy_share_pct=np.array([s.h2_energy_share_pct for s in runs[0]]),
                      ca50_deg=np.array([s.ca50_deg for s in runs[0]]))


def linear_sensitivities(actuation: np.ndarray, outputs: np.ndarray) -> np.ndarray:
    """(4 outputs, 4 actuators) least-squares slopes of ``outputs`` on ``actuation`` (with an intercept)."""
    design = np.column_stack([actuation, np.ones(len(actuation))])
    coefficients, *_ = np.linalg.lstsq(design, outputs, rcond=None)
    return coefficients[:4].T


def local_sensitivities(params: VirtualEngineParams, actuation: np.ndarray) -> np.ndarray:
    """(4 outputs, 4 actuators) steady-state derivatives averaged over the operating points ``actuation`` (N, 4)."""
    span = np.array([a.upper - a.lower for a in ACTUATORS])
    derivatives = np.empty((4, 4))
    for j, step in enumerate(1e-3 * span):
        up, down = actuation.copy(), actuation.copy()
        up[:, j] += step / 2
        down[:, j] -= step / 2
        change = steady_state(params, up, saturate=False).outputs - steady_state(params, down, saturate=False).outputs
        derivatives[:, j] = np.mean(change, axis=0) / step
    return derivatives


def plot_evaluation(path: pathlib.Path, cycle: np.ndarray, measured: np.ndarray, evaluation: Evaluation,
                    title: str) -> None:
    """Measured against simulated outputs over the split, as a PNG at ``path``."""
    figure, axes = plt.subplots(len(OUTPUTS), 1, figsize=(12, 10), sharex=True)
    for i, (ax, signal) in enumerate(zip(axes, OUTPUTS)):
        ax.plot(cycle, measured[:, i], color="0.3", lw=0.8, label="measured")
        ax.plot(cycle, evaluation.with_variability[:, i], color="tab:blue", lw=0.6, alpha=0.5,
                label="virtual engine, variability on")
        ax.plot(cycle, evaluation.deterministic[:, i], color="tab:red", lw=1.0, label="virtual engine, mean response")
        ax.set_ylabel(f"{signal.name} [{signal.unit}]")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("cycle")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)
