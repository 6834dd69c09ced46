"""The GRU plant model: its artifact on disk and the NumPy core that steps it.

The model is the paper's GRU encoder-decoder as the public MATLAB code builds
it (``H2dfDeepMpc``, ``dyn_H2DF_GRU.m``)::

    x = scaled [doi_main, p2m, soi_main, doi_h2, imep_prev]
    FC1(32) ReLU -> FC2(32) ReLU -> FC3(64) ReLU -> GRU(8) -> FC4(64) ReLU -> FC5(32) ReLU -> FC6(4)
    y = unscaled [imep, nox, soot, mprr]

The GRU is PyTorch's ``nn.GRU`` cell (gates in the order r, z, n)::

    r = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
    z = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
    n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
    h' = (1 - z) * n + z * h

An artifact is a directory with ``weights.npz`` (the ``state_dict`` of a
PyTorch module with attributes ``fc1, fc2, fc3, gru, fc4, fc5, fc6``: keys
``fc1.weight``, ``gru.weight_ih_l0``, ...) and ``spec.json`` (format and
version, layer sizes, input and output signals in order with units and
scaling ``scaled = (x - offset) / scale`` in message units, provenance,
metrics). :func:`load_plant` checks all of it and raises
:class:`PlantArtifactError` naming the file, the key, what is wrong and what
to do.

:class:`GruPlant` steps one plant or a batch of plants with the same code in
float64. It folds the scalings and biases into the weight matrices once and
reuses preallocated work buffers, so a step is a few dozen small NumPy calls.
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Mapping

import numpy as np

from h2df_common.artifact import (SPEC_FILE, WEIGHTS_FILE, check_spec_header, check_weights, read_artifact,
                                 write_artifact)
from h2df_common.signals import ACTUATORS, OUTPUTS, output

FORMAT = "h2df-gru-plant"
"""The ``format`` field of every plant spec."""
FORMAT_VERSION = 1
"""The spec version this module writes and reads."""

INPUT_SIGNALS: tuple[tuple[str, str], ...] = (*((a.name, a.unit) for a in ACTUATORS),
                                              ("imep_prev", output("imep").unit))
"""(name, unit) of the model inputs, in order: the actuation and the IMEP of the previous cycle."""
OUTPUT_SIGNALS: tuple[tuple[str, str], ...] = tuple((o.name, o.unit) for o in OUTPUTS)
"""(name, unit) of the model outputs, in order."""
FIT_TRAINER = "h2df plant fit"
"""The ``provenance.trainer`` of a plant h2df fitted: its input scaling is its training data's minimum and range."""

DEFAULT_ARCHITECTURE = {
    "input_size": len(INPUT_SIGNALS),
    "encoder_sizes": [32, 32, 64],
    "hidden_size": 8,
    "decoder_sizes": [64, 32],
    "output_size": len(OUTPUT_SIGNALS),
}
"""Layer sizes of the published model: FC1-FC3 (encoder), the GRU, FC4-FC5 (decoder), FC6 (output)."""

_ZERO = np.zeros(())
"""0 as a 0-d array: ``np.maximum`` takes it faster than the float ``0.0``."""

DEFAULT_PLANT_DIR = pathlib.Path(__file__).resolve().parent / "data" / "plant_test502"
"""The plant artifact shipped with h2df_plant: the GRU fitted to Test_502 by ``make plant-model``."""

REMEDY = "re-create the artifact with `h2df plant fit` or `h2df plant import-matlab`"


class PlantArtifactError(ValueError):
    """A plant artifact that cannot be used; the message names the file, the key, the problem and the fix."""


def weight_shapes(architecture: Mapping) -> dict[str, tuple[int, ...]]:
    """The ``state_dict`` key -> shape of every weight of a plant with these layer sizes, in module order."""
    e1, e2, e3 = architecture["encoder_sizes"]
    d1, d2 = architecture["decoder_sizes"]
    hidden = architecture["hidden_size"]

    def linear(name: str, rows: int, columns: int) -> dict[str, tuple[int, ...]]:
        return {f"{name}.weight": (rows, columns), f"{name}.bias": (rows,)}

    return {
        **linear("fc1", e1, architecture["input_size"]), **linear("fc2", e2, e1), **linear("fc3", e3, e2),
        "gru.weight_ih_l0": (3 * hidden, e3), "gru.weight_hh_l0": (3 * hidden, hidden),
        "gru.bias_ih_l0": (3 * hidden,), "gru.bias_hh_l0": (3 * hidden,),
        **linear("fc4", d1, hidden), **linear("fc5", d2, d1), **linear("fc6", architecture["output_size"], d2),
    }


def plant_spec(input_offset, input_scale, output_offset, output_scale, provenance: dict,
               metrics: dict | None = None, architecture: Mapping = DEFAULT_ARCHITECTURE) -> dict:
    """A plant spec for inputs and outputs scaled as ``(x - offset) / scale`` in message units.

    ``input_*`` are (5,) in the order of :data:`INPUT_SIGNALS`, ``output_*``
    (4,) in the order of :data:`OUTPUT_SIGNALS`; ``provenance`` comes from
    :func:`provenance`, ``metrics`` is any JSON-serialisable summary of the fit.
    """
    def signals(names_units, offsets, scales):
        return [{"name": name, "unit": unit, "offset": float(offset), "scale": float(scale)}
                for (name, unit), offset, scale in zip(names_units, offsets, scales, strict=True)]

    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "architecture": dict(architecture),
        "inputs": signals(INPUT_SIGNALS, input_offset, input_scale),
        "outputs": signals(OUTPUT_SIGNALS, output_offset, output_scale),
        "provenance": provenance,
        "metrics": metrics if metrics is not None else {},
    }


def _check_spec(spec, where: str) -> dict:
    """The architecture of a valid ``spec``; else :class:`PlantArtifactError` saying what is wrong in ``where``."""
    def fail(problem: str):
        raise PlantArtifactError(f"{where}: {problem}; {REMEDY}")

    check_spec_header(spec, FORMAT, FORMAT_VERSION, "an h2df GRU plant artifact", fail)

    architecture = spec.get("architecture")
    if not isinstance(architecture, dict) or set(architecture) != set(DEFAULT_ARCHITECTURE):
        fail(f"'architecture' must have exactly the keys {sorted(DEFAULT_ARCHITECTURE)}")
    for key, default in DEFAULT_ARCHITECTURE.items():
        value = architecture[key]
        if isinstance(default, list):
            if not (isinstance(value, list) and len(value) == len(default)
                    and all(isinstance(v, int) and v > 0 for v in value)):
                fail(f"'architecture.{key}' is {value!r}, expected {len(default)} positive integers")
        elif not (isinstance(value, int) and value > 0):
            fail(f"'architecture.{key}' is {value!r}, expected a positive integer")
    for key, expected in (("inputs", INPUT_SIGNALS), ("outputs", OUTPUT_SIGNALS)):
        size = architecture[f"{key[:-1]}_size"]
        if size != len(expected):
            fail(f"'architecture.{key[:-1]}_size' is {size}, but the plant has {len(expected)} {key}")

        signals = spec.get(key)
        if not isinstance(signals, list) or not all(isinstance(s, dict) for s in signals):
            fail(f"'{key}' must be a list of signals with name, unit, offset and scale")
        found = [(s.get("name"), s.get("unit")) for s in signals]
        if found != list(expected):
            fail(f"'{key}' lists (name, unit) {found}, expected {list(expected)} in this order")
        for s in signals:
            for field in ("offset", "scale"):
                value = s.get(field)
                if not (isinstance(value, (int, float)) and math.isfinite(value)):
                    fail(f"'{key}' signal {s['name']!r}: '{field}' is {value!r}, expected a finite number")
            if s["scale"] <= 0:
                fail(f"'{key}' signal {s['name']!r}: 'scale' is {s['scale']!r}, expected a positive number")
    for key in ("provenance", "metrics"):
        if not isinstance(spec.get(key), dict):
            fail(f"'{key}' must be a JSON object")
    return architecture


def _check_weights(weights: Mapping, architecture: Mapping, where: str) -> dict[str, np.ndarray]:
    """float64 copies of valid ``weights``; else :class:`PlantArtifactError` naming the key in ``where``."""
    return check_weights(weights, weight_shapes(architecture), where,
                         "the layer sizes in the spec (a model of another architecture?)", PlantArtifactError, REMEDY)


def _augmented(weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """``[weight | bias]``: the layer as one matrix acting on its input with a row of ones below it."""
    return np.ascontiguousarray(np.column_stack([weight, bias]))


class _Workspace:
    """Preallocated buffers for n plants stepped together.

    Every layer's input is laid out (features + 1, n): one column per plant,
    with a last row of ones that multiplies the bias column of
    :func:`_augmented` matrices.
    """

    def __init__(self, architecture: Mapping, n: int):
        def with_ones(rows: int) -> np.ndarray:
            buffer = np.empty((rows + 1, n))
            buffer[rows] = 1.0
            return buffer

        hidden = architecture["hidden_size"]
        self.x = with_ones(architecture["input_size"])
        self.actuation = self.x[:-2]                   # rows of the 4 actuators
        self.imep_prev = self.x[-2]                    # row of the previous IMEP
        self.encoded = [with_ones(size) for size in architecture["encoder_sizes"]]
        self.input_gates = np.empty((3 * hidden, n))   # W_i* x + b, for r, z, n
        self.gates = np.empty((3 * hidden, n))         # W_h* h + b, then r, z and n in place
        self.h = with_ones(hidden)                     # the state before the step
        self.h_next = with_ones(hidden)                # the state after it, the decoder's input
        self.decoded = [with_ones(size) for size in architecture["decoder_sizes"]]
        # Views, made once: slicing costs as much as a small NumPy operation.
        self.encoded_values = [buffer[:-1] for buffer in self.encoded]
        self.decoded_values = [buffer[:-1] for buffer in self.decoded]
        self.input_rz, self.input_n = self.input_gates[:2 * hidden], self.input_gates[2 * hidden:]
        self.rz, self.n = self.gates[:2 * hidden], self.gates[2 * hidden:]
        self.r, self.z = self.gates[:hidden], self.gates[hidden:2 * hidden]
        self.h_values, self.h_next_values = self.h[:-1], self.h_next[:-1]


class GruPlant:
    """The GRU plant model in NumPy (float64): one plant or a batch stepped by the same code.

    A plant keeps work buffers between calls; use one instance per thread.
    """

    def __init__(self, weights: Mapping[str, np.ndarray], spec: dict, source: pathlib.Path | None = None):
        """A plant from ``state_dict``-named ``weights`` and a ``spec`` (see :func:`plant_spec`).

        Raises :class:`PlantArtifactError` for a spec or weights that do not
        fit together; ``source``, the artifact directory, names the files in it.
        """
        spec_where = str(source / SPEC_FILE) if source else "plant spec"
        weights_where = str(source / WEIGHTS_FILE) if source else "plant weights"
        self.architecture = _check_spec(spec, spec_where)
        self.weights = _check_weights(weights, self.architecture, weights_where)
        self.spec = spec
        self.hidden_size: int = self.architecture["hidden_size"]
        self._fold()
        self._workspaces: dict[int, _Workspace] = {}

    @property
    def fitted_input_range(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(lowest, highest)`` (5,) of each input in the data the model was fitted on, in message units, for a
        plant of ``h2df plant fit`` (it scales each input by its training data's minimum and range); ``None`` for
        another (the imported MATLAB model is scaled by mean and standard deviation), whose range is not known."""
        if self.spec.get("provenance", {}).get("trainer") != FIT_TRAINER:
            return None
        offset, scale = (np.array([s[f] for s in self.spec["inputs"]]) for f in ("offset", "scale"))
        return offset, offset + scale

    def _fold(self) -> None:
        """The layers as augmented matrices, with the input and output scalings folded in."""
        w, hidden = self.weights, self.hidden_size
        x_offset, x_scale = (np.array([s[f] for s in self.spec["inputs"]]) for f in ("offset", "scale"))
        y_offset, y_scale = (np.array([s[f] for s in self.spec["outputs"]]) for f in ("offset", "scale"))

        # FC1 on scaled inputs: W (x - offset) / scale + b.
        w1 = w["fc1.weight"] / x_scale
        self._encoder = [_augmented(w1, w["fc1.bias"] - w1 @ x_offset),
                         _augmented(w["fc2.weight"], w["fc2.bias"]),
                         _augmented(w["fc3.weight"], w["fc3.bias"])]

        # r and z add both biases; n keeps b_hn inside r * (W_hn h + b_hn). The r and z rows are
        # halved because sigmoid(s) = 0.5 + 0.5 tanh(s / 2), which costs fewer NumPy calls.
        zeros = np.zeros(hidden)
        gate_factor = np.concatenate([np.full(2 * hidden, 0.5), np.ones(hidden)])
        b_ih, b_hh = w["gru.bias_ih_l0"], w["gru.bias_hh_l0"]
        input_bias = b_ih + np.concatenate([b_hh[:2 * hidden], zeros])
        hidden_bias = np.concatenate([zeros, zeros, b_hh[2 * hidden:]])
        self._gru_input = _augmented(gate_factor[:, None] * w["gru.weight_ih_l0"], gate_factor * input_bias)
        self._gru_hidden = _augmented(gate_factor[:, None] * w["gru.weight_hh_l0"], gate_factor * hidden_bias)

        # FC6 to message units: scale * (W a + b) + offset; transposed to give (n, 4) rows.
        self._decoder = [_augmented(w["fc4.weight"], w["fc4.bias"]), _augmented(w["fc5.weight"], w["fc5.bias"])]
        self._output_rows = np.ascontiguousarray(
            _augmented(y_scale[:, None] * w["fc6.weight"], y_scale * w["fc6.bias"] + y_offset).T)

    def initial_state(self, n: int | None = None) -> np.ndarray:
        """The zero hidden state: (hidden_size,) for one plant, (n, hidden_size) for n plants."""
        return np.zeros(self.hidden_size if n is None else (n, self.hidden_size))

    def step(self, u, imep_prev, h) -> tuple[np.ndarray, np.ndarray]:
        """One engine cycle: ``(y, h_next)`` from actuation ``u``, the previous IMEP and the state ``h``.

        One plant: ``u`` (4,) in message units, ``imep_prev`` a float [bar],
        ``h`` (hidden_size,); gives ``y`` (4,) in message units and ``h_next``
        (hidden_size,). n plants: ``u`` (n, 4), ``imep_prev`` (n,), ``h``
        (n, hidden_size) give ``y`` (n, 4) and ``h_next`` (n, hidden_size);
        one ``imep_prev`` (a float) and one ``h`` ((hidden_size,) or (1,
        hidden_size)) stand for all n (n actuations tried from one state).
        The results are new arrays; the arguments are not changed.
        """
        single = np.ndim(u) == 1
        n = 1 if single else len(u)
        ws = self._workspaces.get(n) or self._workspaces.setdefault(n, _Workspace(self.architecture, n))
        ws.actuation[...] = np.asarray(u).reshape(n, -1).T
        ws.imep_prev[...] = imep_prev
        ws.h_values[...] = np.asarray(h).reshape(-1, self.hidden_size).T
        self._encode(ws)
        self._recur(ws)
        y = self._decode(ws)
        h_next = ws.h_next_values.T.copy()
        return (y[0], h_next[0]) if single else (y, h_next)

    def simulate(self, actuation, imep_prev, h0=None) -> tuple[np.ndarray, np.ndarray]:
        """An open-loop run: ``(outputs (T, 4), hidden (T, hidden_size))`` for ``actuation`` (T, 4).

        ``imep_prev`` (T,) is the measured IMEP of each sample's previous
        cycle; ``h0`` (hidden_size,) the state before the first sample (zero
        by default). Equals ``step`` applied sample by sample; the layers that
        do not depend on the state run once over the whole run.
        """
        actuation = np.asarray(actuation, dtype=float)
        run = _Workspace(self.architecture, len(actuation))
        run.actuation[...] = actuation.T
        run.imep_prev[...] = imep_prev
        self._encode(run)

        ws = _Workspace(self.architecture, 1)
        ws.h_values[:, 0] = 0.0 if h0 is None else h0
        for t in range(len(actuation)):
            ws.input_gates[:, 0] = run.input_gates[:, t]
            self._recur(ws)
            ws.h_values[...] = ws.h_next_values
            run.h_next_values[:, t] = ws.h_next_values[:, 0]
        return self._decode(run), run.h_next_values.T.copy()

    def _encode(self, ws: _Workspace) -> None:
        """``ws.x`` through FC1-FC3 (ReLU) to the GRU's input gates ``ws.input_gates``."""
        layer_input = ws.x
        for matrix, out, values in zip(self._encoder, ws.encoded, ws.encoded_values):
            np.dot(matrix, layer_input, out=values)
            np.maximum(out, _ZERO, out=out)   # ReLU; the row of ones stays
            layer_input = out
        np.dot(self._gru_input, layer_input, out=ws.input_gates)

    def _recur(self, ws: _Workspace) -> None:
        """The GRU cell: ``ws.h`` and ``ws.input_gates`` to ``ws.h_next``."""
        np.dot(self._gru_hidden, ws.h, out=ws.gates)
        rz = ws.rz
        rz += ws.input_rz
        np.tanh(rz, out=rz)
        rz *= 0.5
        rz += 0.5                            # r, z = sigmoid of the (halved) sums
        n = ws.n
        n *= ws.r
        n += ws.input_n
        np.tanh(n, out=n)                    # n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
        h_next = ws.h_next_values
        np.subtract(ws.h_values, n, out=h_next)
        h_next *= ws.z
        h_next += n                          # h' = n + z * (h - n) = (1 - z) * n + z * h

    def _decode(self, ws: _Workspace) -> np.ndarray:
        """``ws.h_next`` through FC4-FC5 (ReLU) and FC6 to outputs (n, 4) in message units, a new array."""
        layer_input = ws.h_next
        for matrix, out, values in zip(self._decoder, ws.decoded, ws.decoded_values):
            np.dot(matrix, layer_input, out=values)
            np.maximum(out, _ZERO, out=out)
            layer_input = out
        return np.dot(layer_input.T, self._output_rows)


def save_plant(path: str | pathlib.Path, weights: Mapping[str, np.ndarray], spec: dict) -> pathlib.Path:
    """Write the artifact directory ``path`` (``weights.npz`` in float64 and ``spec.json``); return it.

    Checks ``weights`` and ``spec`` as :func:`load_plant` does first
    (:class:`PlantArtifactError`), never overwrites (``FileExistsError`` if
    ``path`` exists), and appears complete or not at all.
    """
    GruPlant(weights, spec)
    return write_artifact(path, weights, spec, "plant")


def load_plant(path: str | pathlib.Path) -> GruPlant:
    """The plant of the artifact directory ``path``, checked; :class:`PlantArtifactError` says what is wrong."""
    weights, spec = read_artifact(path, "plant", REMEDY, PlantArtifactError)
    return GruPlant(weights, spec, source=pathlib.Path(path))
