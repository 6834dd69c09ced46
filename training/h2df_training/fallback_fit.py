"""Fitting the fallback map (``h2df_agent.fallback_map``) from engine data, verified and corrected with the GRU plant.

1. Data: the aligned cycles of a logged test (a ``.mat`` file such as
   Test_502, read by ``h2df_training.engine_data.read_test_file``) or of a bag
   of ``EngineCycle`` messages (``h2df_training.dataset.read_cycles``, e.g. from
   ``h2df data import``), in message units.
2. Kept: *settled* cycles (over the last ``settle_cycles`` consecutive cycles
   every actuator stayed within ``settle_tolerance`` of its range of its
   present value, so the outputs are close to the actuation's steady state)
   whose NOx, soot and MPRR lie under ``soft_fraction`` of their soft limits.
   The IMEP is not filtered: it is the load the map is for, and step 4 bounds it.
3. Binned by measured IMEP (``bin_width_bar`` wide); each bin with at least
   ``min_cycles_per_bin`` cycles is a knot at the bin's centre, with the median
   of each actuator over the bin's cycles (medians, robust to the outliers of
   a test bench log), brought inside the actuator bounds (a log may hold actuation beyond them: the map commands
   only what the shield lets through).
4. Verified and corrected with the GRU plant in steady state (the actuation
   held for ``steady_cycles`` cycles from the zero state, the model's own IMEP
   fed back): at each knot ``doi_main`` (the load's strongest lever) is
   searched on a grid over its bounds (coarse, then ``doi_main_step_ms``
   around the best) with the other three actuators at their medians; of the
   grid points whose steady-state outputs all stay at most ``(1 - margin)`` x
   their hard limits, the one whose IMEP comes closest to the knot's request
   is kept. A knot without any safe grid point fails the fit.
5. A knot whose steady state falls more than ``reach_tolerance_bar`` short of
   its request, right above one that did too, is left out: the plant cannot
   reach more there safely (or within the actuator bounds), and two such
   knots, each at the same edge with other actuators, would not be safe
   between each other. The first of them stays.
6. The corrected map is verified again at each knot and between each pair of
   neighbours (the midpoint request); all of it goes into the spec. A map
   not safe at all of them fails the fit.

The run directory: ``fallback_map/`` (the artifact), ``fallback_map.png`` and ``config.json``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from dataclasses import dataclass

import matplotlib
import numpy as np
from h2df_agent.fallback_map import ACTUATION_KEY, KNOTS_KEY, FallbackMap, fallback_map_spec, save_fallback_map
from h2df_agent.policy import plant_sha256
from h2df_agent.selector import DEFAULT_MARGIN, output_ceiling
from h2df_common import signals
from h2df_common.artifact import file_sha256, provenance
from h2df_plant.gru import GruPlant, load_plant

from h2df_training.dataset import read_cycles
from h2df_training.engine_data import read_test_file

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)

ARTIFACT_DIR = "fallback_map"
"""The artifact's directory inside a run directory."""

METHOD = ("settled cycles with NOx, soot and MPRR under soft_fraction x their soft limits, binned by measured "
          "IMEP; per-bin medians of each actuator; doi_main then searched on a grid so that the GRU plant held in "
          "steady state meets the bin's centre as closely as it can with every output at most (1 - margin) x "
          "its hard limit")


@dataclass(frozen=True)
class FallbackFitConfig:
    """How the fallback map is fitted."""

    soft_fraction: float = 0.8
    """Cycles are kept when their NOx, soot and MPRR lie under this fraction of their soft limits."""
    settle_cycles: int = 5
    """A cycle is settled when the actuation stayed put over this many consecutive cycles before it."""
    settle_tolerance: float = 0.01
    """'Stayed put': every actuator within this fraction of its range (upper - lower) of its present value."""
    bin_width_bar: float = 0.5
    """Width of the IMEP bins; the knots are their centres."""
    min_cycles_per_bin: int = 50
    """Fewest kept cycles that make a bin a knot."""
    margin: float = DEFAULT_MARGIN
    """Every steady-state output at most (1 - margin) x its hard limit: the selector's default margin."""
    steady_cycles: int = 150
    """Cycles the GRU plant is held at an actuation to reach its steady state (it settles in about 100)."""
    doi_main_step_ms: float = 0.0005
    """Grid step of the doi_main search [ms]: about 0.01 bar of IMEP."""
    reach_tolerance_bar: float = 0.05
    """A knot whose steady-state IMEP falls further short of its request is beyond the plant's safe reach."""

    def __post_init__(self) -> None:
        if not 0.0 < self.soft_fraction <= 1.0:
            raise ValueError(f"soft_fraction must be in (0, 1], got {self.soft_fraction}")
        if not 0.0 <= self.margin < 1.0:
            raise ValueError(f"margin must be in [0, 1), got {self.margin}")
        for name in ("settle_cycles", "min_cycles_per_bin", "steady_cycles"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("settle_tolerance", "bin_width_bar", "doi_main_step_ms", "reach_tolerance_bar"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class FitData:
    """Engine cycles to fit from, in message units; row i is one cycle."""

    actuation: np.ndarray
    """(N, 4) the actuation applied in the cycle."""
    outputs: np.ndarray
    """(N, 4) the outputs measured in it."""
    cycle: np.ndarray
    """(N,) cycle counter (row index of a logged file): consecutive cycles differ by 1."""
    sha256: str
    """Hash of the source (the file's bytes, or the bag's samples)."""


def read_fit_data(path: str | pathlib.Path) -> FitData:
    """The cycles of a logged test file (``.mat``) or of a bag directory of ``EngineCycle`` messages.

    ``FileNotFoundError`` if there is neither; the readers' ``ValueError`` for a file that is not one.
    """
    path = pathlib.Path(path)
    if path.is_file() and path.suffix == ".mat":
        cycles = read_test_file(path)
        return FitData(cycles.actuation, cycles.outputs, cycles.row, file_sha256(path))
    if path.is_dir():
        cycles = read_cycles(path)
        return FitData(cycles.actuation, cycles.outputs, cycles.cycle, cycles.sha256())
    raise FileNotFoundError(f"{path}: neither a logged test file (.mat) nor a bag directory; give Test_502_NoPress.mat "
                            "($H2DF_DATA_DIR) or a bag from `h2df data import`")


def settled(data: FitData, cycles: int, tolerance: float) -> np.ndarray:
    """(N,) bool: over the ``cycles`` consecutive cycles before each, every actuator within ``tolerance`` x its
    range of its present value."""
    span = signals.ACTUATOR_UPPER - signals.ACTUATOR_LOWER
    ok = np.zeros(len(data.cycle), dtype=bool)
    if len(data.cycle) <= cycles:
        return ok
    windows = np.lib.stride_tricks.sliding_window_view(data.actuation, (cycles + 1, len(signals.ACTUATORS)))[:, 0]
    spread = np.max(np.abs(windows - windows[:, -1:]) / span, axis=(1, 2))
    consecutive = data.cycle[cycles:] - data.cycle[:-cycles] == cycles
    ok[cycles:] = (spread <= tolerance) & consecutive
    return ok


def bin_medians(data: FitData, config: FallbackFitConfig) -> dict:
    """The knots from the data: bin centres [bar], median actuation (K, 4) and kept cycles (K,) per bin."""
    soft = signals.OUTPUT_SOFT_LIMITS[1:]
    keep = (settled(data, config.settle_cycles, config.settle_tolerance)
            & np.all(data.outputs[:, 1:] < config.soft_fraction * soft, axis=1)
            & np.isfinite(data.outputs).all(axis=1) & np.isfinite(data.actuation).all(axis=1))
    imep = data.outputs[keep, 0]
    actuation = data.actuation[keep]
    width = config.bin_width_bar
    index = np.floor(imep / width).astype(int)
    centres, medians, counts = [], [], []
    for i in np.unique(index):
        members = index == i
        if np.count_nonzero(members) >= config.min_cycles_per_bin:
            centres.append((i + 0.5) * width)
            medians.append(np.median(actuation[members], axis=0))
            counts.append(int(np.count_nonzero(members)))
    if not centres:
        raise ValueError(f"no IMEP bin of {width} bar holds {config.min_cycles_per_bin} settled cycles under "
                         f"{config.soft_fraction} x the soft limits ({int(keep.sum())} kept of {len(keep)}); "
                         "give more data or lower min_cycles_per_bin")
    return {"imep_ref_bar": np.array(centres), "actuation": np.array(medians), "cycles": np.array(counts),
            "kept": int(keep.sum()), "total": len(keep)}


def steady_state(plant: GruPlant, actuation: np.ndarray, imep_start: np.ndarray, cycles: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The GRU's outputs (n, 4) after holding each actuation (n, 4) for ``cycles`` cycles, and their last change.

    It starts from the zero state with ``imep_start`` (n,) [bar] as the first
    previous IMEP and feeds its own IMEP back, as the plant node's surrogate
    does. The change (n, 4) of the last cycle shows whether it settled.
    """
    hidden, imep = plant.initial_state(len(actuation)), np.asarray(imep_start, dtype=float)
    outputs = before = None
    for _ in range(cycles):
        before = outputs
        outputs, hidden = plant.step(actuation, imep, hidden)
        imep = outputs[:, 0]
    return outputs, np.abs(outputs - before) if before is not None else np.full_like(outputs, np.nan)


def correct_doi_main(plant: GruPlant, requests: np.ndarray, medians: np.ndarray, config: FallbackFitConfig
                     ) -> np.ndarray:
    """The knots' actuation (K, 4): the medians, with the safe doi_main whose steady-state IMEP is closest to the
    request.

    The search runs on a grid ten times coarser than ``doi_main_step_ms`` over
    the whole range first, then on the fine grid around the best coarse
    point. Raises ``ValueError`` naming the knot when no doi_main keeps it safe.
    """
    doi = signals.actuator("doi_main")
    best = np.full(len(requests), (doi.lower + doi.upper) / 2)
    half_width = (doi.upper - doi.lower) / 2
    for step in (10 * config.doi_main_step_ms, config.doi_main_step_ms):
        offsets = np.arange(-half_width, half_width + step / 2, step)
        grid = np.clip(best[:, None] + offsets, doi.lower, doi.upper)           # (K, G)
        trial = np.repeat(medians, len(offsets), axis=0)
        trial[:, 0] = grid.ravel()
        outputs, _ = steady_state(plant, trial, np.repeat(requests, len(offsets)), config.steady_cycles)
        outputs = outputs.reshape(len(requests), len(offsets), -1)
        safe = np.all(outputs <= output_ceiling(config.margin), axis=2)
        for k, request in enumerate(requests):
            if not safe[k].any():
                raise ValueError(f"no doi_main keeps the GRU plant's steady state within {1 - config.margin:.2f} x "
                                 f"the hard limits at the knot {request} bar (other actuators {medians[k].tolist()}); "
                                 "the data or the plant model is off, or the margin is too large")
            error = np.where(safe[k], np.abs(outputs[k, :, 0] - request), np.inf)
            best[k] = grid[k, np.argmin(error)]
        half_width = step
    corrected = medians.copy()
    corrected[:, 0] = best
    return corrected


def within_reach(knots: list, config: FallbackFitConfig) -> np.ndarray:
    """(K,) bool: which of the verified ``knots`` (in request order) the map keeps. Left out: a knot whose steady
    state falls more than ``config.reach_tolerance_bar`` short of its request right above one that did too."""
    short = np.array([knot["imep_error_bar"] < -config.reach_tolerance_bar for knot in knots])
    return ~(short & np.concatenate([[False], short[:-1]]))


def verification(plant: GruPlant, requests: np.ndarray, actuation: np.ndarray, config: FallbackFitConfig) -> list:
    """Per request: the actuation, the GRU's steady-state outputs, the IMEP error, each output's margin, safe or not."""
    outputs, change = steady_state(plant, actuation, requests, config.steady_cycles)
    ceiling = output_ceiling(config.margin)
    return [{"imep_ref_bar": float(r),
             "actuation": dict(zip(signals.ACTUATOR_FIELDS, u.tolist())),
             "steady_state": dict(zip(signals.OUTPUT_FIELDS, y.tolist())),
             "steady_state_last_change": float(np.max(c / signals.OUTPUT_HARD_LIMITS)),
             "imep_error_bar": float(y[0] - r),
             "margin_to_hard": dict(zip(signals.OUTPUT_NAMES, (1.0 - y / signals.OUTPUT_HARD_LIMITS).tolist())),
             "safe": bool(np.all(y <= ceiling))}
            for r, u, y, c in zip(requests, actuation, outputs, change)]


def summary(knots: list, between: list, config: FallbackFitConfig) -> dict:
    """What the map achieves: IMEP errors at the knots, the smallest margins, whether all is safe."""
    error = np.array([k["imep_error_bar"] for k in knots])
    everything = knots + between
    return {
        "knots_rms_imep_error_bar": float(np.sqrt(np.mean(error ** 2))),
        "knots_max_abs_imep_error_bar": float(np.max(np.abs(error))),
        "knots_within_0.05_bar": int(np.count_nonzero(np.abs(error) <= 0.05)),
        "min_margin_to_hard": {name: float(min(k["margin_to_hard"][name] for k in everything))
                               for name in signals.OUTPUT_NAMES},
        "required_margin": config.margin,
        "all_safe": all(k["safe"] for k in everything),
        "largest_last_change_of_hard_limit": float(max(k["steady_state_last_change"] for k in everything)),
    }


def fit_fallback_map(data_path: str | pathlib.Path, plant_dir: str | pathlib.Path, config: FallbackFitConfig,
                     run_dir: str | pathlib.Path) -> dict:
    """Fit the map from ``data_path`` and verify it with the plant at ``plant_dir``; write ``run_dir``; the spec.

    ``FileExistsError`` if ``run_dir`` exists; ``ValueError`` for data that
    gives no knot, a knot that cannot be made safe or a map not safe between knots; each before writing.
    """
    run_dir = pathlib.Path(run_dir)
    if run_dir.exists():
        raise FileExistsError(f"{run_dir} exists; a run directory is never overwritten: choose another --out")
    data = read_fit_data(data_path)
    plant = load_plant(plant_dir)
    bins = bin_medians(data, config)
    actuation = correct_doi_main(plant, bins["imep_ref_bar"], signals.clip_to_bounds(bins["actuation"]), config)
    knots = verification(plant, bins["imep_ref_bar"], actuation, config)
    kept = within_reach(knots, config)
    requests, actuation = bins["imep_ref_bar"][kept], actuation[kept]
    knots = [knot for knot, keep in zip(knots, kept) if keep]

    weights = {KNOTS_KEY: requests, ACTUATION_KEY: actuation}
    fit = {"method": METHOD, "config": dataclasses.asdict(config), "data": str(data_path),
           "data_cycles": bins["total"], "cycles_kept": bins["kept"],
           "bins": [{"imep_ref_bar": float(r), "cycles": int(n),
                     "median_actuation": dict(zip(signals.ACTUATOR_FIELDS, u.tolist()))}
                    for r, n, u in zip(bins["imep_ref_bar"], bins["cycles"], bins["actuation"])],
           "beyond_reach": bins["imep_ref_bar"][~kept].tolist()}
    plant_entry = {"path": str(plant_dir), "sha256": plant_sha256(plant_dir)}
    evaluated = FallbackMap(weights, fallback_map_spec(len(requests), config.margin, plant_entry, fit, {}, {}))
    middle = (requests[1:] + requests[:-1]) / 2
    between = verification(plant, middle, evaluated.actuation(middle), config)
    unsafe = [round(k["imep_ref_bar"], 3) for k in knots + between if not k["safe"]]
    if unsafe:
        raise ValueError(f"the map's steady state is above {1 - config.margin:.2f} x a hard limit at the requests "
                         f"{unsafe} bar (between knots: the plant is not linear there); the data or the plant "
                         "model is off, or the margin is too large (nothing written)")
    spec = fallback_map_spec(
        len(requests), config.margin, plant_entry, fit,
        {"method": f"the GRU plant held {config.steady_cycles} cycles at the map's actuation for each knot and "
                   "each midpoint between neighbouring knots, from the zero state",
         "summary": summary(knots, between, config), "knots": knots, "between_knots": between},
        provenance({"data": data.sha256}, dataclasses.asdict(config), None))
    save_fallback_map(run_dir / ARTIFACT_DIR, weights, spec)
    (run_dir / "config.json").write_text(json.dumps(
        {"fallback_fit": dataclasses.asdict(config), "data": str(data_path), "plant": str(plant_dir)}, indent=2) + "\n")
    plot_fallback_map(run_dir / "fallback_map.png", spec, bins)
    return spec


def plot_fallback_map(path: pathlib.Path, spec: dict, bins: dict) -> None:
    """The map's four actuators against the request (with the data's bin medians), and what it achieves."""
    verified = spec["verification"]
    requests = np.array([k["imep_ref_bar"] for k in verified["knots"]])
    figure, axes = plt.subplots(2, 3, figsize=(14, 7))
    for i, (ax, actuator) in enumerate(zip(axes.flat[:4], signals.ACTUATORS)):
        ax.plot(bins["imep_ref_bar"], bins["actuation"][:, i], "o", color="0.6", label="data: bin median")
        ax.plot(requests, [k["actuation"][actuator.field] for k in verified["knots"]], "-o", color="tab:blue",
                ms=3, label="fallback map")
        ax.axhline(actuator.lower, color="0.6", lw=0.6, ls=":")
        ax.axhline(actuator.upper, color="0.6", lw=0.6, ls=":")
        ax.set_xlabel("load request [bar]")
        ax.set_ylabel(f"{actuator.name} [{actuator.unit}]")
    axes.flat[0].legend()
    imep_ax, margin_ax = axes.flat[4], axes.flat[5]
    everything = sorted(verified["knots"] + verified["between_knots"], key=lambda k: k["imep_ref_bar"])
    reference = np.array([k["imep_ref_bar"] for k in everything])
    imep_ax.plot(reference, reference, color="k", lw=0.8, ls="--", label="request")
    imep_ax.plot(reference, [k["steady_state"]["imep_bar"] for k in everything], "-o", ms=3, color="tab:blue",
                 label="GRU steady state")
    imep_ax.set_xlabel("load request [bar]")
    imep_ax.set_ylabel("IMEP [bar]")
    imep_ax.legend()
    for name in signals.OUTPUT_NAMES:
        margin_ax.plot(reference, [1.0 - k["margin_to_hard"][name] for k in everything], "-o", ms=3, label=name)
    margin_ax.axhline(1.0 - spec["margin"], color="tab:red", lw=1.0, label="allowed (1 - margin)")
    margin_ax.set_xlabel("load request [bar]")
    margin_ax.set_ylabel("steady-state output / hard limit")
    margin_ax.legend(fontsize=8)
    figure.suptitle(f"fallback map: {len(requests)} knots, RMS IMEP error at the knots "
                    f"{verified['summary']['knots_rms_imep_error_bar']:.3f} bar, all safe: "
                    f"{verified['summary']['all_safe']}")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
