"""Logged test-bench files of the public H2DF data (MATLAB v7.3, or v5/v7 as MATLAB saves by default) as aligned
per-cycle arrays.

The file layout, the row filter and the one-row alignment follow
``shared/data/h2df_engine/README.md`` and the public training code
(``getDatasets_480.m``):

- keep rows with ``mabx_Control_Mode == 2`` (random excitation) and ``mabx_DOI_H2 > 0``;
- the FPGA outputs are logged one row late: the inputs of row t pair with
  IMEP and MPRR of row t+1 of the file (the next kept row, where the kept
  rows are consecutive, as in Test_502) and with NOx and soot of row t; the
  previous IMEP of that sample is the IMEP of row t;
- P2M is computed from the injection timings as the public code does,
  P2M = ((SOIpre - SOImain) / 360 / (rpm / 60) - DOIpre) * 1e6 with rpm from
  ``fpga_lastCycle_engine_speed``: the published model was trained on it (the
  logged ``mabx_P2M`` differs by about 7.5 us, and scores soot 1.8 % worse).

Everything is converted to the units of the ROS messages (``h2df_common.signals``).
"""

from __future__ import annotations

import pathlib
import warnings
from dataclasses import dataclass

import h5py
import numpy as np
import scipy.io

from h2df_training.data_files import FETCH_COMMAND
from h2df_training.dataset import Cycles

ROW_FILTER = "mabx_Control_Mode == 2 and mabx_DOI_H2 > 0"
ALIGNMENT = ("inputs of row t with IMEP and MPRR of row t+1 (FPGA logs one row late) "
             "and NOx and soot of row t; previous IMEP = IMEP of row t; "
             "P2M = ((SOIpre - SOImain) / 360 / (rpm / 60) - DOIpre) * 1e6 from the injection timings")

# file signal -> (factor to message units, what it is)
INPUT_SIGNALS = {
    "mabx_DOImain": 1e3,       # s -> ms
    "mabx_P2M": 1.0,           # us (logged; replaced by the P2M computed from the timings below)
    "mabx_SOImain": 1.0,       # deg bTDC
    "mabx_DOI_H2": 1e3,        # s -> ms
}
TIMING_SIGNALS = ("mabx_SOIpre", "mabx_DOIpre", "fpga_lastCycle_engine_speed")
"""What P2M is computed from: pilot start [deg bTDC], pilot duration [s], engine speed [rpm]."""
OUTPUT_SIGNALS = {
    "fpga_lastCycle_IMEP": 1e-5,   # Pa -> bar (logged one row late)
    "can_NOx_NOx": 1.0,            # ppm
    "mabx_SOOT": 1.0,              # mg/m^3
    "fpga_lastCycle_MPRR": 1e-5,   # Pa/deg -> bar/deg (logged one row late)
}
CONTEXT_SIGNALS = {
    "mabx_Engine_RPM": 1.0,
    "mabx_H2_Energy_Percent": 1.0,   # computed one row late: row t+1 holds the share of row t's actuation
    "fpga_lastCycle_agMFB50": 1.0,   # CA50, deg aTDC (logged one row late)
    "mabx_RngStop_Level1": 1.0,
    "mabx_RngStop_Level2": 1.0,
}
FILTER_SIGNALS = ("mabx_Control_Mode",)
SIGNALS_READ = (*INPUT_SIGNALS, *OUTPUT_SIGNALS, *CONTEXT_SIGNALS, *FILTER_SIGNALS, *TIMING_SIGNALS)
"""Every signal :func:`read_test_file` reads from a logged test."""
OPTIONAL_SIGNALS = ("mabx_P2M", "mabx_Engine_RPM", "mabx_H2_Energy_Percent", "fpga_lastCycle_agMFB50")
"""What a logged test may lack (the public training code reads none of them): the logged P2M (the computed one is
used), the engine speed (``fpga_lastCycle_engine_speed`` stands in), the hydrogen share and CA50 (not measured:
NaN; the virtual engine's fit needs them)."""
_FACTORS = {**INPUT_SIGNALS, **OUTPUT_SIGNALS, **CONTEXT_SIGNALS}
"""Signal -> its factor to message units; a signal not here is read as it is."""
MPRR_MOTORED_BAR_PER_DEG = 1.4
"""The engine's MPRR without combustion (at 1500 rpm): no firing cycle falls below it (0.1 % of Test_502's and
Test_507's cycles are below 1.47 bar/deg, their medians 4.0 and 4.7)."""
MPRR_TENTHS_FACTOR = 10.0
"""What a logged test whose MPRR median lies below :data:`MPRR_MOTORED_BAR_PER_DEG` is taken to log MPRR in tenths
of: the public training code multiplies the MPRR of Test_480_to_481_conc.mat by 10 before it uses it."""


class LoggedTestNote(UserWarning):
    """What reading a logged test changed beyond the unit conversions (:attr:`AlignedCycles.corrections`)."""


@dataclass(frozen=True)
class AlignedCycles:
    """Aligned samples of one test, in message units; row i of every array is one engine cycle."""

    actuation: np.ndarray
    """(N, 4) applied DOI main [ms], P2M [us], SOI main [deg bTDC], DOI H2 [ms]."""
    outputs: np.ndarray
    """(N, 4) measured IMEP [bar], NOx [ppm], soot [mg/m^3], MPRR [bar/deg]."""
    imep_prev_bar: np.ndarray
    """(N,) IMEP of the previous cycle [bar], the model's fifth input."""
    engine_speed_rpm: np.ndarray
    """(N,) engine speed."""
    h2_energy_share_pct: np.ndarray
    """(N,) hydrogen share of the fuel energy, percent."""
    ca50_deg: np.ndarray
    """(N,) crank angle of 50 % mass fraction burned."""
    safety_stop_level1: np.ndarray
    """(N,) bool, the bench's level-1 range stop."""
    safety_stop_level2: np.ndarray
    """(N,) bool, the bench's level-2 range stop."""
    row: np.ndarray
    """(N,) row index t of the sample in the file (before filtering)."""
    corrections: tuple[str, ...] = ()
    """What the reading changed beyond the unit conversions, in words (none for the public files)."""

    def __len__(self) -> int:
        return len(self.outputs)


def as_cycles(aligned: AlignedCycles) -> Cycles:
    """The samples of a logged test as the dataset's :class:`Cycles` (cycle number = row in the file)."""
    return Cycles(aligned.actuation, aligned.imep_prev_bar, aligned.outputs, aligned.row)


def load_matlab_v5(path: pathlib.Path, what: str, **options) -> dict:
    """The variables of a MATLAB v5/v7 .mat file (``scipy.io.loadmat`` with ``options``); for a file it cannot read, a
    ``ValueError`` saying so and that ``what`` was expected (a v7.3 file is HDF5: h5py reads it)."""
    try:
        return scipy.io.loadmat(path, **options)
    except Exception as error:   # scipy's parser raises MatReadError, ValueError or IndexError on what it cannot read
        raise ValueError(f"{path}: not a MATLAB v5/v7 .mat file ({type(error).__name__}: {error}); "
                         f"expected {what}") from None


def _test_signals(path: pathlib.Path) -> dict[str, np.ndarray]:
    """Every signal of :data:`SIGNALS_READ` from the one test of a logged test file, MATLAB v7.3 (HDF5: a group) or
    v5/v7 (a struct), each a flat float array in the file's units."""
    try:
        file = h5py.File(path, "r")
    except OSError as error:
        variables = load_matlab_v5(path, f"a logged test, MATLAB v7.3 or v5/v7 (as v7.3, HDF5: {error})",
                                   simplify_cells=True)
        return _signals({name: value for name, value in variables.items() if not name.startswith("__")}, "struct",
                        path)
    with file:
        return _signals({name: file[name] for name in file.keys() if not name.startswith("#")}, "group", path)


def _signals(variables: dict, kind: str, path: pathlib.Path) -> dict[str, np.ndarray]:
    """:func:`_test_signals` from the file's top-level ``variables`` (name -> value), of which one must be a test
    ``kind`` (others, a note saved beside it say, are not read)."""
    tests = [name for name, value in variables.items() if isinstance(value, (h5py.Group, dict))]
    if len(tests) != 1:
        raise ValueError(f"{path}: expected one test {kind} (like 'Test_502_NoPress'), found {list(variables)}")
    name = tests[0]
    test = variables[name]
    for signal in SIGNALS_READ:
        if signal not in test and signal not in OPTIONAL_SIGNALS:
            raise ValueError(f"{path}: signal {signal!r} missing from {kind} {name!r}; "
                             f"is this a test-bench file of the public H2DF data?")
    return {signal: np.asarray(test[signal], dtype=float).ravel() for signal in SIGNALS_READ if signal in test}


def p2m_from_timings_us(soi_pre_deg, soi_main_deg, doi_pre_s, engine_speed_rpm) -> np.ndarray:
    """Pilot-to-main separation [us]: the time from the pilot's end to the main injection's start."""
    return ((soi_pre_deg - soi_main_deg) / 360.0 / (engine_speed_rpm / 60.0) - doi_pre_s) * 1e6


def _complete_context(raw: dict[str, np.ndarray]) -> list[str]:
    """Stand-ins in ``raw`` for the context signals of :data:`OPTIONAL_SIGNALS` the file lacks; what they are, in
    words."""
    notes = []
    if "mabx_Engine_RPM" not in raw:
        raw["mabx_Engine_RPM"] = raw["fpga_lastCycle_engine_speed"]
        notes.append("mabx_Engine_RPM not logged: the engine speed is fpga_lastCycle_engine_speed")
    for name in ("mabx_H2_Energy_Percent", "fpga_lastCycle_agMFB50"):
        if name not in raw:
            raw[name] = np.full(len(raw["mabx_Control_Mode"]), np.nan)
            notes.append(f"{name} not logged: not measured (NaN) in every cycle")
    return notes


def _correct_mprr_scale(raw: dict[str, np.ndarray], late: np.ndarray) -> list[str]:
    """MPRR in ``raw`` times :data:`MPRR_TENTHS_FACTOR` if the file logs it in tenths (its median over the rows
    ``late`` below :data:`MPRR_MOTORED_BAR_PER_DEG`); what was done, in words."""
    median = np.nanmedian(raw["fpga_lastCycle_MPRR"][late])
    if not median < MPRR_MOTORED_BAR_PER_DEG:
        return []
    raw["fpga_lastCycle_MPRR"] *= MPRR_TENTHS_FACTOR
    return [f"MPRR multiplied by {MPRR_TENTHS_FACTOR:g}: its median, {median:.3g} bar/deg, lies below the engine's "
            f"without combustion ({MPRR_MOTORED_BAR_PER_DEG} bar/deg), so the file logs it in tenths (as the public "
            f"code takes Test_480_to_481_conc.mat)"]


def read_test_file(path: str | pathlib.Path) -> AlignedCycles:
    """The aligned samples of a logged test (e.g. ``Test_502_NoPress.mat``).

    Reads MATLAB v7.3 (HDF5, as the public files are) and v5/v7 (MATLAB's
    default ``save``). Raises ``FileNotFoundError`` if the file is absent and
    ``ValueError`` naming what is wrong for a file that is neither, has no
    single test, lacks a signal, or has signals of unequal length. A file that
    lacks a signal of :data:`OPTIONAL_SIGNALS` or logs MPRR in tenths is read
    so, saying so (:class:`LoggedTestNote`, :attr:`AlignedCycles.corrections`).
    """
    path = pathlib.Path(path)
    if not path.is_file():
        problem = "is a directory, not a logged test file" if path.is_dir() else "does not exist"
        raise FileNotFoundError(f"{path} {problem} (`{FETCH_COMMAND}` downloads the public data; README, Data)")
    raw = {name: values * _FACTORS.get(name, 1.0) for name, values in _test_signals(path).items()}
    lengths = {len(v) for v in raw.values()}
    if len(lengths) != 1:
        raise ValueError(f"{path}: signals have different lengths {sorted(lengths)}")
    corrections = _complete_context(raw)

    keep = np.flatnonzero((raw["mabx_Control_Mode"] == 2) & (raw["mabx_DOI_H2"] > 0))
    if len(keep) < 2:
        raise ValueError(f"{path}: fewer than 2 rows pass the filter {ROW_FILTER}")
    # Row t and row t+1 of the file, which holds t's FPGA outputs even where it does not pass the filter itself
    # (the excitation paused there): the cycle after a gap is not the one that answered t. The last kept row has
    # no answer in the filtered rows, so it is left out, as the public code leaves it out.
    rows = keep[:-1]
    late = rows + 1

    def stack(names: dict, at: np.ndarray) -> np.ndarray:
        return np.column_stack([raw[name][at] for name in names])

    corrections += _correct_mprr_scale(raw, late)
    for correction in corrections:
        warnings.warn(f"{path.name}: {correction}", LoggedTestNote, stacklevel=2)
    raw["mabx_P2M"] = p2m_from_timings_us(
        raw["mabx_SOIpre"], raw["mabx_SOImain"], raw["mabx_DOIpre"], raw["fpga_lastCycle_engine_speed"])
    outputs = np.column_stack([
        raw["fpga_lastCycle_IMEP"][late], raw["can_NOx_NOx"][rows],
        raw["mabx_SOOT"][rows], raw["fpga_lastCycle_MPRR"][late]])
    return AlignedCycles(
        actuation=stack(INPUT_SIGNALS, rows),
        outputs=outputs,
        imep_prev_bar=raw["fpga_lastCycle_IMEP"][rows],
        engine_speed_rpm=raw["mabx_Engine_RPM"][rows],
        h2_energy_share_pct=raw["mabx_H2_Energy_Percent"][late],
        ca50_deg=raw["fpga_lastCycle_agMFB50"][late],
        safety_stop_level1=raw["mabx_RngStop_Level1"][rows] > 0,
        safety_stop_level2=raw["mabx_RngStop_Level2"][rows] > 0,
        row=rows,
        corrections=tuple(corrections),
    )
