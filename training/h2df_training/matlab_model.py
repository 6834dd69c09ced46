"""The published MATLAB GRU plant models as h2df plant artifacts.

Source: ``alexwin9478/H2dfDnnTrainExpData`` (Zenodo DOI 10.5281/zenodo.16902579),
A. Winkler, V. Sharma, D. Gordon, A. Norouzi, Apache License 2.0; see
``shared/data/h2df_engine/README.md``.

A ``Par_*.mat`` file (MATLAB v5, struct ``Par``) holds FC1-FC6 as
``WFc1, bFc1, ..., WFc6, bFc6`` and the GRU as input weights ``wz, wr, wh``,
recurrent weights ``Rz, Rr, Rh`` and biases ``bz, br, bh``, with (public code,
``dyn_H2DF_GRU.m``)::

    z = sigmoid(wz x + Rz h + bz),  r = sigmoid(wr x + Rr h + br),
    h~ = tanh(wh x + r * (Rh h) + bh),  h' = z * h + (1 - z) * h~

That is PyTorch's GRU cell (:mod:`h2df_plant.gru`) with gates (r, z, n) =
(r, z, h~): MATLAB's update gate z weighs the old state as PyTorch's z does,
``bh`` is the input-side candidate bias ``b_in``, and the hidden-side biases
``b_hr, b_hz, b_hn`` are zero. The model without IMEP feedback (0282) has four
inputs; it becomes a plant whose weight on the previous IMEP is zero.

The normalisation file (arrays ``label``, ``mean``, ``std``; scaled =
(x - mean) / std) is in the file units (Pa, s, us, deg, ppm, mg/m^3, Pa/deg);
the artifact's scaling is converted to message units.
"""

from __future__ import annotations

import pathlib

import numpy as np
from h2df_common.artifact import file_sha256, provenance
from h2df_plant.gru import DEFAULT_ARCHITECTURE, INPUT_SIGNALS, OUTPUT_SIGNALS, GruPlant, plant_spec, weight_shapes
from h2df_common.signals import ACTUATOR_NAMES, OUTPUT_NAMES

from h2df_training.data_files import FETCH_COMMAND
from h2df_training.dataset import Scaling, split_chronological
from h2df_training.engine_data import INPUT_SIGNALS as FILE_INPUTS
from h2df_training.engine_data import OUTPUT_SIGNALS as FILE_OUTPUTS
from h2df_training.engine_data import as_cycles, load_matlab_v5, read_test_file
from h2df_training.metrics import fit_metrics

ATTRIBUTION = ("Published H2DF GRU plant model, alexwin9478/H2dfDnnTrainExpData (Zenodo DOI "
               "10.5281/zenodo.16902579), A. Winkler, V. Sharma, D. Gordon, A. Norouzi, Apache License 2.0")

PAR_FIELDS: dict[str, tuple[str, int | None]] = {
    **{f"{kind}Fc{i}": (f"fc{i}.{name}", None) for i in range(1, 7) for kind, name in (("W", "weight"), ("b", "bias"))},
    **{f"{kind}{gate}": (key, index)
       for kind, key in (("w", "gru.weight_ih_l0"), ("R", "gru.weight_hh_l0"), ("b", "gru.bias_ih_l0"))
       for index, gate in enumerate("rzh")},
}
"""``Par`` field -> (``state_dict`` key, gate block r=0, z=1, n=2 of a GRU tensor, or None for a whole tensor)."""

NORMALISATION_LABELS = {**{name: name for name in (*ACTUATOR_NAMES, *OUTPUT_NAMES)}, "imep_prev": "imep_old"}
"""h2df signal name -> its label in the normalisation file."""

FILE_UNIT_FACTORS = {**dict(zip(ACTUATOR_NAMES, FILE_INPUTS.values(), strict=True)),
                     **dict(zip(OUTPUT_NAMES, FILE_OUTPUTS.values(), strict=True)),
                     "imep_prev": FILE_OUTPUTS["fpga_lastCycle_IMEP"]}
"""h2df signal name -> factor from the file's unit to the message unit (the data import's factors)."""


def _load_mat(path: pathlib.Path, what: str) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist ({what}; `{FETCH_COMMAND}` downloads the published models)")
    return load_matlab_v5(path, what, squeeze_me=True, struct_as_record=False)


def read_par(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """The published model's weights from ``Par_*.mat``, as a ``state_dict`` for :class:`GruPlant`.

    Raises ``ValueError`` naming the file and field for a file that is not
    MATLAB v5, has no struct ``Par``, or lacks a field or has one of another shape.
    """
    path = pathlib.Path(path)
    par = _load_mat(path, "a published model Par_*.mat").get("Par")
    if not hasattr(par, "_fieldnames"):
        raise ValueError(f"{path}: no struct 'Par'; expected a published model file "
                         "such as Par_2024_0008_0008_0271.mat")
    missing = [field for field in PAR_FIELDS if field not in par._fieldnames]
    if missing:
        raise ValueError(f"{path}: Par lacks the field(s) {', '.join(missing)}; is this a published GRU model?")

    hidden = DEFAULT_ARCHITECTURE["hidden_size"]
    weights = {key: np.zeros(shape) for key, shape in weight_shapes(DEFAULT_ARCHITECTURE).items()}
    for field, (key, gate) in PAR_FIELDS.items():
        target = weights[key] if gate is None else weights[key][gate * hidden:(gate + 1) * hidden]
        value = np.asarray(getattr(par, field), dtype=float)
        if field == "WFc1" and value.shape == (target.shape[0], target.shape[1] - 1):
            target = target[:, :-1]   # the model without IMEP feedback: zero weight on the previous IMEP
        if value.shape != target.shape:
            raise ValueError(f"{path}: Par.{field} has shape {value.shape}, expected {target.shape} "
                             "(the published models' layer sizes)")
        target[...] = value
    return weights


def read_normalisation(path: str | pathlib.Path) -> tuple[dict[str, float], dict[str, float]]:
    """``(offset, scale)`` per h2df signal name in message units, from the published normalisation file.

    Raises ``ValueError`` naming the file and label for a missing label or a
    non-finite or non-positive value.
    """
    path = pathlib.Path(path)
    content = _load_mat(path, "the normalisation file 2024_480_to_507_GRU_normalized_post.mat")
    if not all(key in content for key in ("label", "mean", "std")):
        raise ValueError(f"{path}: expected arrays 'label', 'mean' and 'std' (the published normalisation file)")
    labels = [str(label) for label in np.atleast_1d(content["label"])]
    offset, scale = {}, {}
    for name, label in NORMALISATION_LABELS.items():
        if label not in labels:
            raise ValueError(f"{path}: no label {label!r} (found {', '.join(labels)})")
        i = labels.index(label)
        mean, std = float(np.atleast_1d(content["mean"])[i]), float(np.atleast_1d(content["std"])[i])
        if not (np.isfinite(mean) and np.isfinite(std) and std > 0):
            raise ValueError(f"{path}: label {label!r} has mean {mean}, std {std}; expected finite, std > 0")
        offset[name], scale[name] = FILE_UNIT_FACTORS[name] * mean, FILE_UNIT_FACTORS[name] * std
    return offset, scale


def import_matlab_model(par_path: str | pathlib.Path, norm_path: str | pathlib.Path) -> tuple[dict, dict]:
    """``(weights, spec)`` of the published model, with provenance (file names and SHA-256) and no metrics yet."""
    par_path, norm_path = pathlib.Path(par_path), pathlib.Path(norm_path)
    weights = read_par(par_path)
    offset, scale = read_normalisation(norm_path)
    inputs, outputs = [name for name, _ in INPUT_SIGNALS], [name for name, _ in OUTPUT_SIGNALS]
    spec = plant_spec(
        [offset[n] for n in inputs], [scale[n] for n in inputs], [offset[n] for n in outputs],
        [scale[n] for n in outputs],
        provenance(
            {par_path.name: file_sha256(par_path), norm_path.name: file_sha256(norm_path)},
            config={"source": "import-matlab", "par": par_path.name, "normalisation": norm_path.name},
            seed=None, attribution=ATTRIBUTION,
            conversion="GRU gates (r, z, n) = MATLAB (r, z, h~), hidden-side biases zero; scaling converted "
                       "from the file units to message units"))
    return weights, spec


def evaluate_on_test_file(plant: GruPlant, test_file: str | pathlib.Path) -> dict:
    """The plant's open-loop fit on a logged test, as the published model was scored.

    One :meth:`GruPlant.simulate` run over all aligned samples from a zero
    state (those with a value not measured left out, as a bag's are), fed the
    measured previous IMEP and the P2M of :func:`engine_data.read_test_file`
    (computed from the timings); metrics (:func:`fit_metrics`) over ``all``
    samples and over the ``test`` part (the last 5 %, the same run's tail).
    RMSPE uses the range of the first 80 % of the targets, as for a plant fit
    on this test.
    """
    test_file = pathlib.Path(test_file)
    samples = as_cycles(read_test_file(test_file)).measured()
    predicted, _ = plant.simulate(samples.actuation, samples.imep_prev)

    train, val, test = split_chronological(samples)
    train_range = Scaling.fit(train).output_scale
    tail = slice(len(train) + len(val), None)
    return {
        "data": test_file.name,
        "data_sha256": file_sha256(test_file),
        "method": "one open-loop run over all aligned samples with every value finite from a zero hidden state, "
                  "measured previous IMEP fed in, P2M computed from the injection timings as in the public code; "
                  "'test' is the run's last 5 %; RMSPE relative to the range of the first 80 % of the targets",
        "samples": {"all": len(samples), "test": len(test)},
        "all": fit_metrics(predicted, samples.outputs, train_range),
        "test": fit_metrics(predicted[tail], samples.outputs[tail], train_range),
    }
