"""The GRU plant core: the artifact round trip, every way an artifact can be broken, and stepping."""

from __future__ import annotations

import json

import numpy as np
import pytest
from h2df_common.artifact import SPEC_FILE, WEIGHTS_FILE, provenance
from h2df_plant.gru import (DEFAULT_ARCHITECTURE, GruPlant, PlantArtifactError, load_plant, plant_spec, save_plant,
                            weight_shapes)

HIDDEN = DEFAULT_ARCHITECTURE["hidden_size"]


def random_plant_parts(seed: int = 0) -> tuple[dict, dict]:
    """Weights of the default architecture drawn at random, with every bias non-zero, and a spec."""
    rng = np.random.default_rng(seed)
    weights = {key: rng.normal(scale=0.4, size=shape) for key, shape in weight_shapes(DEFAULT_ARCHITECTURE).items()}
    spec = plant_spec(input_offset=[0.17, 420.0, -10.0, 1.5, -0.7], input_scale=[0.33, 1000.0, 25.0, 3.0, 12.4],
                      output_offset=[-0.7, 11.0, 0.0, 0.7], output_scale=[12.4, 1490.0, 10.0, 137.0],
                      provenance=provenance({"synthetic": "0" * 64}, {"seed": seed}, seed))
    return weights, spec


def actuation_samples(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """n actuations (n, 4) and previous IMEPs (n,) spread over the actuator ranges."""
    rng = np.random.default_rng(seed)
    u = rng.uniform([0.17, 430.0, -10.0, 1.5], [0.5, 1400.0, 10.0, 4.0], size=(n, 4))
    return u, rng.uniform(3.0, 10.0, size=n)


def reference_step(weights: dict, spec: dict, u, imep_prev, h):
    """The model written out as its docstring states it (PyTorch's GRU cell), without any folding."""
    def affine(name, x):
        return weights[f"{name}.weight"] @ x + weights[f"{name}.bias"]

    def sigmoid(s):
        return 1.0 / (1.0 + np.exp(-s))

    x_offset, x_scale = (np.array([s[f] for s in spec["inputs"]]) for f in ("offset", "scale"))
    y_offset, y_scale = (np.array([s[f] for s in spec["outputs"]]) for f in ("offset", "scale"))
    a = (np.append(u, imep_prev) - x_offset) / x_scale
    for name in ("fc1", "fc2", "fc3"):
        a = np.maximum(affine(name, a), 0.0)
    gi = weights["gru.weight_ih_l0"] @ a + weights["gru.bias_ih_l0"]
    gh = weights["gru.weight_hh_l0"] @ h + weights["gru.bias_hh_l0"]
    r = sigmoid(gi[:HIDDEN] + gh[:HIDDEN])
    z = sigmoid(gi[HIDDEN:2 * HIDDEN] + gh[HIDDEN:2 * HIDDEN])
    n = np.tanh(gi[2 * HIDDEN:] + r * gh[2 * HIDDEN:])
    h_next = (1.0 - z) * n + z * h
    a = h_next
    for name in ("fc4", "fc5"):
        a = np.maximum(affine(name, a), 0.0)
    return affine("fc6", a) * y_scale + y_offset, h_next


@pytest.fixture
def parts():
    return random_plant_parts()


@pytest.fixture
def artifact(parts, tmp_path):
    """A saved random plant."""
    return save_plant(tmp_path / "plant", *parts)


def test_step_follows_the_documented_equations(parts):
    plant = GruPlant(*parts)
    u, imep_prev = actuation_samples(30)
    h = h_reference = plant.initial_state()
    for k in range(len(u)):
        y, h = plant.step(u[k], imep_prev[k], h)
        y_reference, h_reference = reference_step(*parts, u[k], imep_prev[k], h_reference)
        np.testing.assert_allclose(y, y_reference, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(h, h_reference, rtol=1e-12, atol=1e-12)


def test_round_trip_keeps_weights_spec_and_behaviour(parts, artifact):
    weights, spec = parts
    loaded = load_plant(artifact)
    assert sorted(p.name for p in artifact.iterdir()) == [SPEC_FILE, WEIGHTS_FILE]
    assert loaded.spec == json.loads(json.dumps(spec))
    for key, value in weights.items():
        np.testing.assert_array_equal(loaded.weights[key], value)
    u, imep_prev = actuation_samples(5)
    np.testing.assert_array_equal(loaded.simulate(u, imep_prev)[0], GruPlant(*parts).simulate(u, imep_prev)[0])


def test_save_never_overwrites(parts, artifact):
    with pytest.raises(FileExistsError, match="never overwritten"):
        save_plant(artifact, *parts)


def test_save_refuses_a_broken_plant_and_writes_nothing(parts, tmp_path):
    weights, spec = parts
    weights["fc3.bias"] = np.full(weights["fc3.bias"].shape, np.nan)
    with pytest.raises(PlantArtifactError, match="'fc3.bias' has 64 non-finite"):
        save_plant(tmp_path / "plant", weights, spec)
    assert list(tmp_path.iterdir()) == []


def _rewrite_weights(artifact, change):
    with np.load(artifact / WEIGHTS_FILE) as npz:
        weights = dict(npz)
    change(weights)
    np.savez(artifact / WEIGHTS_FILE, **weights)


def _rewrite_spec(artifact, change):
    spec = json.loads((artifact / SPEC_FILE).read_text())
    change(spec)
    (artifact / SPEC_FILE).write_text(json.dumps(spec))


def _swap_first_inputs(spec):
    spec["inputs"][0], spec["inputs"][1] = spec["inputs"][1], spec["inputs"][0]


def _truncate(file):
    data = file.read_bytes()
    file.write_bytes(data[:len(data) // 2])


CORRUPTIONS = {
    "missing key": (lambda a: _rewrite_weights(a, lambda w: w.pop("gru.bias_hh_l0")),
                    r"weights\.npz: key\(s\) gru\.bias_hh_l0 missing"),
    "unexpected key": (lambda a: _rewrite_weights(a, lambda w: w.update({"fc7.weight": np.ones(3)})),
                       r"weights\.npz: unexpected key\(s\) fc7\.weight"),
    "wrong shape": (lambda a: _rewrite_weights(a, lambda w: w.update({"fc2.weight": w["fc2.weight"][:, :31]})),
                    r"weights\.npz: key 'fc2\.weight' has shape \(32, 31\), expected \(32, 32\)"),
    "NaN weight": (lambda a: _rewrite_weights(a, lambda w: w["gru.weight_hh_l0"].__setitem__((3, 4), np.nan)),
                   r"weights\.npz: key 'gru\.weight_hh_l0' has 1 non-finite values"),
    "wrong signal order": (lambda a: _rewrite_spec(a, _swap_first_inputs),
                           r"spec\.json: 'inputs' lists \(name, unit\) \[\('p2m', 'us'\), \('doi_main'.*in this order"),
    "wrong unit": (lambda a: _rewrite_spec(a, lambda s: s["outputs"][3].update({"unit": "Pa_per_deg"})),
                   r"spec\.json: 'outputs' lists .*'Pa_per_deg'"),
    "NaN scale": (lambda a: _rewrite_spec(a, lambda s: s["outputs"][1].update({"scale": float("nan")})),
                  r"spec\.json: 'outputs' signal 'nox': 'scale' is nan"),
    "zero scale": (lambda a: _rewrite_spec(a, lambda s: s["inputs"][2].update({"scale": 0.0})),
                   r"spec\.json: 'inputs' signal 'soi_main': 'scale' is 0\.0, expected a positive"),
    "bad format version": (lambda a: _rewrite_spec(a, lambda s: s.update({"version": 99})),
                           r"spec\.json: 'version' is 99; this h2df reads version 1"),
    "other format": (lambda a: _rewrite_spec(a, lambda s: s.update({"format": "onnx"})),
                     r"spec\.json: 'format' is 'onnx'"),
    "architecture of another plant": (
        lambda a: _rewrite_spec(a, lambda s: s["architecture"].update({"hidden_size": 16})),
        r"weights\.npz: key 'gru\.weight_ih_l0' has shape \(24, 64\), expected \(48, 64\)"),
    "truncated npz": (lambda a: _truncate(a / WEIGHTS_FILE), r"weights\.npz: not a readable \.npz file"),
    "garbled npz": (lambda a: (a / WEIGHTS_FILE).write_bytes(b"\x00garbage" * 50),
                    r"weights\.npz: not a readable \.npz file"),
    "truncated json": (lambda a: _truncate(a / SPEC_FILE), r"spec\.json: not valid JSON"),
    "json not an object": (lambda a: (a / SPEC_FILE).write_text("[1, 2]"), r"spec\.json: expected a JSON object"),
    "missing spec": (lambda a: (a / SPEC_FILE).unlink(), r"spec\.json: missing"),
}


@pytest.mark.parametrize("corrupt, message", CORRUPTIONS.values(), ids=CORRUPTIONS.keys())
def test_load_names_what_is_wrong(artifact, corrupt, message):
    corrupt(artifact)
    with pytest.raises(PlantArtifactError, match=message) as error:
        load_plant(artifact)
    assert "h2df plant fit" in str(error.value)   # and says what to do


def test_load_of_no_artifact_says_so(tmp_path):
    with pytest.raises(PlantArtifactError, match="no plant artifact there"):
        load_plant(tmp_path / "absent")


def test_batched_step_equals_single_steps(parts):
    plant = GruPlant(*parts)
    u, imep_prev = actuation_samples(7)
    h = np.random.default_rng(2).normal(scale=0.5, size=(7, HIDDEN))
    y, h_next = plant.step(u, imep_prev, h)
    assert y.shape == (7, 4) and h_next.shape == (7, HIDDEN)
    for i in range(7):
        y_i, h_i = plant.step(u[i], imep_prev[i], h[i])
        assert y_i.shape == (4,) and h_i.shape == (HIDDEN,)
        np.testing.assert_allclose(y[i], y_i, rtol=1e-13, atol=1e-10)
        np.testing.assert_allclose(h_next[i], h_i, rtol=1e-13, atol=1e-13)


def test_one_state_stands_for_a_batch_of_actuations(parts):
    # the selector tries n actuations from the observer's one state: one h and one previous IMEP for all rows
    plant = GruPlant(*parts)
    u, _ = actuation_samples(5)
    h = np.random.default_rng(4).normal(scale=0.5, size=HIDDEN)
    expected = plant.step(u, np.full(5, 6.2), np.tile(h, (5, 1)))
    for shared in (h, h[None]):
        for result, wanted in zip(plant.step(u, 6.2, shared), expected):
            np.testing.assert_array_equal(result, wanted)
    with pytest.raises(ValueError):
        plant.step(u, 6.2, np.zeros((2, HIDDEN)))   # neither one state nor one per actuation


def test_simulate_equals_repeated_steps(parts):
    plant = GruPlant(*parts)
    u, imep_prev = actuation_samples(200)
    h0 = np.random.default_rng(3).normal(scale=0.5, size=HIDDEN)
    outputs, hidden = plant.simulate(u, imep_prev, h0)
    h = h0
    for k in range(len(u)):
        y, h = plant.step(u[k], imep_prev[k], h)
        np.testing.assert_allclose(outputs[k], y, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(hidden[k], h, rtol=1e-12, atol=1e-12)


def test_results_are_new_arrays_and_arguments_stay(parts):
    plant = GruPlant(*parts)
    u, imep_prev = actuation_samples(2)
    h = plant.initial_state()
    y1, h1 = plant.step(u[0], imep_prev[0], h)
    kept_y, kept_h = y1.copy(), h1.copy()
    plant.step(u[1], imep_prev[1], h1)
    np.testing.assert_array_equal(y1, kept_y)
    np.testing.assert_array_equal(h1, kept_h)
    np.testing.assert_array_equal(h, 0.0)


@pytest.mark.parametrize("n, shape", [(None, (HIDDEN,)), (64, (64, HIDDEN))])
def test_initial_state_is_zero(parts, n, shape):
    h = GruPlant(*parts).initial_state(n)
    assert h.shape == shape and not h.any()
