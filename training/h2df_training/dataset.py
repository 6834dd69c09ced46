"""Training data for the plant model from any bag of ``EngineCycle`` messages.

Works the same on an imported test-bench file (``h2df data import``), a bag
recorded on the rig, or one recorded on the virtual rig. Each sample is one
engine cycle k: the actuation applied in k and the IMEP of cycle k-1 (the
model's inputs) and the outputs measured in k. The previous IMEP is the
``imep_bar`` of the message of cycle k-1, so the first message of a bag, and
any message after a lost cycle, gives no sample. Samples with a non-finite
value are dropped too.

The split is chronological (train, then validation, then test: 80/15/5 %),
and the scaling is fitted on the training part only.
"""

from __future__ import annotations

import hashlib
import pathlib
from dataclasses import dataclass

import numpy as np
from h2df_common.bag import bag_topic_types, read_messages
from h2df_common.signals import ACTUATOR_FIELDS, OUTPUT_FIELDS
from h2df_common.topics import ENGINE_CYCLE_TOPIC

SPLIT_FRACTIONS = (0.80, 0.15, 0.05)
"""Train, validation and test shares of a bag's samples, in this order in time (the paper's split)."""
SPLITS = ("train", "val", "test", "all")
MIN_SAMPLES = 100
"""Fewest samples a bag must give: the test part then has at least 5."""


@dataclass(frozen=True)
class Cycles:
    """Aligned samples in message units; row i of every array is one engine cycle."""

    actuation: np.ndarray
    """(N, 4) DOI main [ms], P2M [us], SOI main [deg bTDC], DOI H2 [ms] applied in the cycle."""
    imep_prev: np.ndarray
    """(N,) IMEP of the previous cycle [bar], the model's fifth input."""
    outputs: np.ndarray
    """(N, 4) IMEP [bar], NOx [ppm], soot [mg/m^3], MPRR [bar/deg] measured in the cycle."""
    cycle: np.ndarray
    """(N,) cycle counter of the message (for an imported file: its row index)."""

    def __len__(self) -> int:
        return len(self.outputs)

    def part(self, start: int, stop: int) -> Cycles:
        """Samples ``start`` to ``stop`` (exclusive)."""
        return Cycles(self.actuation[start:stop], self.imep_prev[start:stop],
                      self.outputs[start:stop], self.cycle[start:stop])

    def inputs(self) -> np.ndarray:
        """(N, 5) model inputs: the actuation and the previous IMEP."""
        return np.column_stack([self.actuation, self.imep_prev])

    def measured(self) -> Cycles:
        """The samples whose inputs and outputs are all finite: a logged test's sensor dropouts left out."""
        keep = np.isfinite(self.inputs()).all(axis=1) & np.isfinite(self.outputs).all(axis=1)
        return Cycles(self.actuation[keep], self.imep_prev[keep], self.outputs[keep], self.cycle[keep])

    def sha256(self) -> str:
        """Hash of the arrays' values (float64/int64 bytes), which identifies the data whatever bag holds it."""
        digest = hashlib.sha256()
        for array, dtype in ((self.actuation, float), (self.imep_prev, float), (self.outputs, float),
                             (self.cycle, np.int64)):
            digest.update(np.ascontiguousarray(array, dtype=dtype).tobytes())
        return digest.hexdigest()


@dataclass(frozen=True)
class Scaling:
    """Per-signal ``scaled = (x - offset) / scale``: offset the training minimum, scale the training range.

    With this scaling, an error of 0.01 in a scaled output is 1 % RMSPE, so
    the training loss weighs the outputs as the metric does.
    """

    input_offset: np.ndarray
    """(5,) for DOI main, P2M, SOI main, DOI H2, previous IMEP."""
    input_scale: np.ndarray
    """(5,) likewise."""
    output_offset: np.ndarray
    """(4,) for IMEP, NOx, soot, MPRR."""
    output_scale: np.ndarray
    """(4,) likewise: max - min of the training targets, the ``train_range`` of the RMSPE."""

    @classmethod
    def fit(cls, train: Cycles) -> Scaling:
        """The scaling of ``train``; ``ValueError`` if a signal is constant there."""
        inputs = train.inputs()
        names = (*ACTUATOR_FIELDS, "imep_prev_bar", *OUTPUT_FIELDS)
        lows = np.concatenate([inputs.min(axis=0), train.outputs.min(axis=0)])
        spans = np.concatenate([np.ptp(inputs, axis=0), np.ptp(train.outputs, axis=0)])
        constant = [name for name, span in zip(names, spans) if not span > 0]
        if constant:
            raise ValueError(f"{', '.join(constant)} constant over the training part: a bag with excitation "
                             "of every actuator is needed to fit a plant model")
        return cls(lows[:5], spans[:5], lows[5:], spans[5:])

    def scale_inputs(self, cycles: Cycles) -> np.ndarray:
        """(N, 5) scaled model inputs of ``cycles``."""
        return (cycles.inputs() - self.input_offset) / self.input_scale

    def scale_outputs(self, outputs: np.ndarray) -> np.ndarray:
        """Outputs (..., 4) in message units to scaled units."""
        return (outputs - self.output_offset) / self.output_scale


@dataclass(frozen=True)
class Dataset:
    """A bag's samples split chronologically, with the scaling of its training part."""

    bag: pathlib.Path
    """Where the samples were read from."""
    train: Cycles
    """First 80 % of the samples."""
    val: Cycles
    """Next 15 %, for early stopping."""
    test: Cycles
    """Last 5 %, held back."""
    scaling: Scaling
    """Fitted on ``train`` only."""
    sha256: str
    """Hash of all samples (:meth:`Cycles.sha256`)."""

    def split(self, name: str) -> Cycles:
        """The part called ``name``: ``train``, ``val``, ``test`` or ``all`` (the three in time order)."""
        self.rows(name)   # checks the name
        if name != "all":
            return getattr(self, name)
        parts = (self.train, self.val, self.test)
        return Cycles(*(np.concatenate([getattr(p, f) for p in parts])
                        for f in ("actuation", "imep_prev", "outputs", "cycle")))

    def rows(self, name: str) -> slice:
        """Where the part called ``name`` lies in ``split("all")``."""
        val_start, test_start = len(self.train), len(self.train) + len(self.val)
        bounds = {"train": (0, val_start), "val": (val_start, test_start),
                  "test": (test_start, test_start + len(self.test)), "all": (0, test_start + len(self.test))}
        if name not in bounds:
            raise ValueError(f"unknown split {name!r}; choose one of {', '.join(SPLITS)}")
        return slice(*bounds[name])

    @property
    def train_range(self) -> np.ndarray:
        """(4,) max - min of the training targets, for the RMSPE."""
        return self.scaling.output_scale


def read_cycles(bag: str | pathlib.Path, topic: str = ENGINE_CYCLE_TOPIC) -> Cycles:
    """The samples of the ``EngineCycle`` messages on ``topic`` of ``bag``, in cycle order.

    Raises ``FileNotFoundError`` if ``bag`` is no rosbag2 bag and
    ``ValueError`` if it cannot be read (damaged or cut short), has no
    ``EngineCycle`` messages on ``topic`` or has a cycle number twice.
    """
    bag = pathlib.Path(bag)
    if not (bag / "metadata.yaml").is_file():
        raise FileNotFoundError(f"{bag} is not a rosbag2 bag (no metadata.yaml); import data with `h2df data import`")
    if bag_topic_types(bag, [topic]).get(topic) != "h2df_msgs/msg/EngineCycle":
        found = ", ".join(f"{t} ({m})" for t, m in sorted(bag_topic_types(bag).items())) or "none"
        raise ValueError(f"{bag} has no h2df_msgs/msg/EngineCycle topic {topic}; its topics: {found}")

    fields = ("cycle", "imep_bar", *ACTUATOR_FIELDS, *OUTPUT_FIELDS)
    rows = np.array([[getattr(m, f) for f in fields] for _, _, m in read_messages(bag, [topic])], dtype=float)
    if not len(rows):
        raise ValueError(f"{bag} has no messages on {topic}; record the engine cycles or import them with "
                         "`h2df data import`")
    rows = rows[np.argsort(rows[:, 0], kind="stable")]
    cycle = rows[:, 0].astype(np.int64)
    if np.any(np.diff(cycle) == 0):
        raise ValueError(f"{bag}: cycle {cycle[1:][np.diff(cycle) == 0][0]} appears twice on {topic}; "
                         "a bag must hold one source's cycles")
    follows = np.diff(cycle) == 1   # message i+1 has a previous cycle (message i)
    actuation, outputs, imep_prev = rows[1:, 2:6], rows[1:, 6:10], rows[:-1, 1]
    return Cycles(actuation[follows], imep_prev[follows], outputs[follows], cycle[1:][follows]).measured()


def split_chronological(cycles: Cycles) -> tuple[Cycles, Cycles, Cycles]:
    """Train, validation and test parts in time order, with the shares of ``SPLIT_FRACTIONS``."""
    n = len(cycles)
    train_end = int(np.floor(SPLIT_FRACTIONS[0] * n))
    val_end = int(np.floor((SPLIT_FRACTIONS[0] + SPLIT_FRACTIONS[1]) * n))
    return cycles.part(0, train_end), cycles.part(train_end, val_end), cycles.part(val_end, n)


def load_dataset(bag: str | pathlib.Path) -> Dataset:
    """The split, scaled samples of ``bag``; ``ValueError`` if it gives fewer than ``MIN_SAMPLES``."""
    cycles = read_cycles(bag)
    if len(cycles) < MIN_SAMPLES:
        raise ValueError(f"{bag} gives {len(cycles)} samples (consecutive cycles with finite values); "
                         f"at least {MIN_SAMPLES} are needed to split it 80/15/5")
    train, val, test = split_chronological(cycles)
    return Dataset(pathlib.Path(bag), train, val, test, Scaling.fit(train), cycles.sha256())
