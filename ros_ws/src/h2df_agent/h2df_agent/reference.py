"""Load references (IMEP requests) per engine cycle: generated steps and ramps, a user's CSV load cycle, or a bag.

The same generator makes the training episodes of the Gymnasium env, the
validation cycle and the reference node's default, so that all three draw from
one distribution.
"""

from __future__ import annotations

import csv
import io
import math
import pathlib
import warnings
from dataclasses import dataclass

import numpy as np
from h2df_common.bag import read_messages
from h2df_common.signals import CYCLE_TIME_S
from h2df_common.topics import ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC

CSV_COLUMN = "imep_ref_bar"
"""The one column a load-cycle CSV must have: requested IMEP per cycle, bar."""
CSV_TIME_COLUMN = "time_s"
"""An optional column of a load-cycle CSV: each row's time [s], for a cycle not given one row per engine cycle."""
CSV_DELIMITERS = (",", ";", "\t")
"""The column separators a load-cycle CSV may have; the header line tells which. A spreadsheet in a locale with the
decimal comma (German, French) saves its CSV with ';' and writes 5,5 for 5.5."""


@dataclass(frozen=True)
class ReferenceConfig:
    """How generated load references look."""

    imep_min_bar: float = 3.0
    """Lowest requested IMEP: the bottom of a bench's load cycle (Test_502 has 0.5 % of its cycles below 4 bar; the
    GRU plant reaches 2.8 bar at the lowest injection durations)."""
    imep_max_bar: float = 9.0
    """Highest requested IMEP: the data's 99th percentile (9.07 bar), under the 9.5 bar soft limit."""
    hold_cycles: tuple[int, int] = (20, 250)
    """Range of the number of cycles a level is held (1.6 to 20 s)."""
    ramp_cycles: tuple[int, int] = (10, 400)
    """Range of a ramp's length in cycles (0.8 to 32 s: short ramps and a bench's slow ones)."""
    ramp_probability: float = 0.4
    """Chance that a change of level is a ramp rather than a step."""
    small_change_probability: float = 0.3
    """Chance that the next level lies within ``small_change_bar`` of the last (else anywhere in the range):
    steps of any size, the small ones as often as a bench makes them."""
    small_change_bar: float = 0.8
    """Largest small change of level [bar]."""


class LoadCycleNote(UserWarning):
    """What :func:`note_outside_trained_range` says of a load cycle (``h2df`` prints it as ``note: ...``)."""


def note_outside_trained_range(reference: np.ndarray) -> None:
    """Warn (:class:`LoadCycleNote`) with :func:`outside_trained_range`'s words, if it has any for ``reference``."""
    if note := outside_trained_range(reference):
        warnings.warn(note, LoadCycleNote, stacklevel=2)


def outside_trained_range(reference: np.ndarray, config: ReferenceConfig = ReferenceConfig()) -> str:
    """A note, in words, for a load cycle ``reference`` [bar] that asks for loads outside ``config``'s range, the
    generated references' that the shipped policies were trained on; ``""`` when every request lies in it."""
    reference = np.asarray(reference, dtype=float)
    below, above = reference < config.imep_min_bar, reference > config.imep_max_bar
    if not (below.any() or above.any()):
        return ""
    note = (f"the load cycle asks for {reference.min():.2f} to {reference.max():.2f} bar, {below.mean():.0%} of its "
            f"cycles below and {above.mean():.0%} above the {config.imep_min_bar:g} to {config.imep_max_bar:g} bar "
            f"the shipped policies were trained on")
    return note + ("; near the IMEP limit the selector holds such requests back (docs/selector.md)" if above.any()
                   else "")


def generate_load_reference(n_cycles: int, rng: np.random.Generator,
                            config: ReferenceConfig = ReferenceConfig()) -> np.ndarray:
    """``n_cycles`` IMEP requests in bar: random levels held, joined by steps or ramps.

    Deterministic for a given ``rng`` state; every value lies in
    ``[config.imep_min_bar, config.imep_max_bar]``.
    """
    if n_cycles < 1:
        raise ValueError(f"n_cycles must be at least 1, got {n_cycles}")
    reference = np.empty(n_cycles)
    low, high = config.imep_min_bar, config.imep_max_bar
    level = rng.uniform(low, high)
    k = 0
    while k < n_cycles:
        hold = int(rng.integers(config.hold_cycles[0], config.hold_cycles[1] + 1))
        reference[k:k + hold] = level
        k += hold
        if rng.random() < config.small_change_probability:
            target = float(np.clip(level + rng.uniform(-config.small_change_bar, config.small_change_bar), low, high))
        else:
            target = rng.uniform(low, high)
        if k < n_cycles and rng.random() < config.ramp_probability:
            ramp = int(rng.integers(config.ramp_cycles[0], config.ramp_cycles[1] + 1))
            reference[k:k + ramp] = np.linspace(level, target, ramp + 1)[1:][: n_cycles - k]
            k += ramp
        level = target
    return reference


def read_load_cycle_csv(path: str | pathlib.Path) -> np.ndarray:
    """The load request of each engine cycle of a CSV load cycle, in bar: its ``imep_ref_bar`` column.

    One row per engine cycle; or, with a column ``time_s`` (:data:`CSV_TIME_COLUMN`) whose rows are not one engine
    cycle apart, the rows at their times, linear in between (a bench's 1 Hz cycle). Other columns are ignored. What
    spreadsheets write is taken as it comes: a UTF-8 byte-order mark, CRLF line ends, spaces around the column
    names, columns separated by ``;`` or a tab (:data:`CSV_DELIMITERS`) with a decimal comma (``5,5``), and a file
    that is not UTF-8 (read as Latin-1: the columns and their numbers are ASCII either way). Raises ``ValueError``
    naming the file and row when the column is missing, a value is not a finite positive number, a time not after
    the one before, or there are no rows.
    """
    path = pathlib.Path(path)
    reader, delimiter = _load_cycle_table(path)

    def number(row_number: int, row: dict, column: str) -> tuple[str, float]:
        cell = (row[column] or "").strip()
        try:
            return cell, float(cell if delimiter == "," else cell.replace(",", "."))
        except ValueError:
            raise ValueError(f"{path}:{row_number}: {column}={cell!r} is not a number") from None

    timed = CSV_TIME_COLUMN in reader.fieldnames
    values, times = [], []
    for row_number, row in enumerate(reader, start=2):
        cell, value = number(row_number, row, CSV_COLUMN)
        if not math.isfinite(value) or value <= 0.0:
            raise ValueError(f"{path}:{row_number}: {CSV_COLUMN}={cell!r} must be a finite IMEP above 0 bar")
        values.append(value)
        if timed:
            cell, time = number(row_number, row, CSV_TIME_COLUMN)
            if not math.isfinite(time) or (times and time <= times[-1]):
                raise ValueError(f"{path}:{row_number}: {CSV_TIME_COLUMN}={cell!r} must be a finite time after the "
                                 f"row before's")
            times.append(time)
    if not values:
        raise ValueError(f"{path}: no rows under {CSV_COLUMN!r}")
    return _on_engine_cycles(np.array(times), np.array(values)) if timed else np.array(values)


def _load_cycle_table(path: pathlib.Path) -> tuple[csv.DictReader, str]:
    """The rows of the load-cycle CSV ``path`` and its column separator; its column names stripped."""
    if not path.is_file():
        raise FileNotFoundError(f"load cycle {path} does not exist")
    data = path.read_bytes()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    header = text.partition("\n")[0]
    delimiter = next((d for d in CSV_DELIMITERS
                      if CSV_COLUMN in [name.strip().strip('"') for name in header.split(d)]), ",")
    reader = csv.DictReader(io.StringIO(text, newline=""), delimiter=delimiter)
    if reader.fieldnames is not None:
        reader.fieldnames = [name.strip() for name in reader.fieldnames]
    if reader.fieldnames is None or CSV_COLUMN not in reader.fieldnames:
        raise ValueError(f"{path}: no column {CSV_COLUMN!r} (found {reader.fieldnames}); "
                         f"a load cycle has one row per engine cycle with the requested IMEP in bar, its columns "
                         f"separated by ',', ';' or a tab")
    return reader, delimiter


def _on_engine_cycles(times_s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` given at increasing ``times_s``, at each engine cycle from the first time to the last: the values
    as they are where the rows are one engine cycle apart (within 1 us), else linear between the rows."""
    steps = np.diff(times_s)
    if np.all(np.abs(steps - CYCLE_TIME_S) < 1e-6):
        return values
    cycles = int(np.floor((times_s[-1] - times_s[0]) / CYCLE_TIME_S + 1e-9)) + 1
    return np.interp(times_s[0] + CYCLE_TIME_S * np.arange(cycles), times_s, values)


def read_bag_reference(path: str | pathlib.Path) -> np.ndarray:
    """The load request per cycle of a recorded bag, in bar, indexed by cycle number.

    The bag's ``LoadReference`` stream on ``/h2df/reference`` (a cycle with
    several keeps the last); if it has none, the bench's requests in its
    ``EngineCycle`` stream, where the request sent with cycle k applies to
    cycle k+1, as the MABX bridge forwards it. Cycles before the first request
    take the first one; a cycle without one keeps the one before it.

    Raises ``FileNotFoundError`` if ``path`` is no bag and ``ValueError`` naming
    the cycle when a request is not a finite IMEP above 0 bar or the bag has none.
    """
    requests: dict[int, float] = {}
    for _, _, message in read_messages(path, [REFERENCE_TOPIC]):
        requests[int(message.cycle)] = float(message.imep_ref_bar)
    if not requests:
        for _, _, message in read_messages(path, [ENGINE_CYCLE_TOPIC]):
            if message.load_request_valid:
                requests[int(message.cycle) + 1] = float(message.load_request_imep_bar)
    if not requests:
        raise ValueError(f"{path}: no LoadReference on {REFERENCE_TOPIC} and no bench load request in its engine "
                         "cycles; record the run with the recorder node or use a generated or CSV reference")
    for cycle, value in requests.items():
        if not math.isfinite(value) or value <= 0.0:
            raise ValueError(f"{path}: the request for cycle {cycle} is {value} bar; it must be a finite IMEP above 0")
    cycles = np.array(sorted(requests))
    values = np.array([requests[c] for c in cycles])
    # For each cycle 0..last, the latest request at or before it (the first one before any).
    latest = np.searchsorted(cycles, np.arange(cycles[-1] + 1), side="right") - 1
    return values[np.maximum(latest, 0)]
