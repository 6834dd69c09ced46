"""Load references (IMEP requests) per engine cycle: generated steps and ramps, a user's CSV load cycle, or a bag.

The same generator makes the training episodes of the Gymnasium env, the
validation cycle and the reference node's default, so that all three draw from
one distribution.
"""

from __future__ import annotations

import csv
import math
import pathlib
from dataclasses import dataclass

import numpy as np
from h2df_plant.bag import read_messages
from h2df_plant.topics import ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC

CSV_COLUMN = "imep_ref_bar"
"""The one column a load-cycle CSV must have: requested IMEP per cycle, bar."""


@dataclass(frozen=True)
class ReferenceConfig:
    """How generated load references look."""

    imep_min_bar: float = 4.5
    """Lowest requested IMEP (inside the data's 5th..95th percentile, 4.2..9.1 bar)."""
    imep_max_bar: float = 8.8
    """Highest requested IMEP."""
    hold_cycles: tuple[int, int] = (40, 160)
    """Range of the number of cycles a level is held."""
    ramp_cycles: tuple[int, int] = (15, 80)
    """Range of a ramp's length in cycles."""
    ramp_probability: float = 0.5
    """Chance that a change of level is a ramp rather than a step."""


def generate_load_reference(n_cycles: int, rng: np.random.Generator,
                            config: ReferenceConfig = ReferenceConfig()) -> np.ndarray:
    """``n_cycles`` IMEP requests in bar: random levels held, joined by steps or ramps.

    Deterministic for a given ``rng`` state; every value lies in
    ``[config.imep_min_bar, config.imep_max_bar]``.
    """
    if n_cycles < 1:
        raise ValueError(f"n_cycles must be at least 1, got {n_cycles}")
    reference = np.empty(n_cycles)
    level = rng.uniform(config.imep_min_bar, config.imep_max_bar)
    k = 0
    while k < n_cycles:
        hold = int(rng.integers(config.hold_cycles[0], config.hold_cycles[1] + 1))
        reference[k:k + hold] = level
        k += hold
        target = rng.uniform(config.imep_min_bar, config.imep_max_bar)
        if k < n_cycles and rng.random() < config.ramp_probability:
            ramp = int(rng.integers(config.ramp_cycles[0], config.ramp_cycles[1] + 1))
            reference[k:k + ramp] = np.linspace(level, target, ramp + 1)[1:][: n_cycles - k]
            k += ramp
        level = target
    return reference


def read_load_cycle_csv(path: str | pathlib.Path) -> np.ndarray:
    """The ``imep_ref_bar`` column of a CSV load cycle, one row per cycle, in bar.

    Raises ``ValueError`` naming the file and row when the column is missing, a
    value is not a finite positive number, or there are no rows.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load cycle {path} does not exist")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or CSV_COLUMN not in reader.fieldnames:
            raise ValueError(f"{path}: no column {CSV_COLUMN!r} (found {reader.fieldnames}); "
                             f"a load cycle has one row per engine cycle with the requested IMEP in bar")
        values = []
        for row_number, row in enumerate(reader, start=2):
            text = (row[CSV_COLUMN] or "").strip()
            try:
                value = float(text)
            except ValueError:
                raise ValueError(f"{path}:{row_number}: {CSV_COLUMN}={text!r} is not a number") from None
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"{path}:{row_number}: {CSV_COLUMN}={text!r} must be a finite IMEP above 0 bar")
            values.append(value)
    if not values:
        raise ValueError(f"{path}: no rows under {CSV_COLUMN!r}")
    return np.array(values)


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
