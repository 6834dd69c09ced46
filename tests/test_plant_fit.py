"""`h2df plant fit` and `h2df plant eval`: a short fit of the real code on a slice of Test_502."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from h2df_plant.gru import load_plant

from h2df_training import cli
from h2df_training.data_files import TEST_502
from h2df_training.data_import import import_test_file
from h2df_training.dataset import load_dataset
from h2df_training.metrics import fit_metrics
from h2df_training.plant_fit import FitConfig, PlantNetwork, load_config, train_network, window_starts

SMALL = {"max_epochs": 40, "validate_every": 5, "batch_windows": 64, "window": 24, "warmup": 4, "stride": 8,
         "learning_rate": 0.003, "seed": 1}
"""A fit of a few seconds: 320 gradient steps."""


@pytest.fixture(scope="module")
def bag(engine_data_dir, tmp_path_factory):
    """The first 5,000 samples of Test_502: 3,999 to train on, 750 to validate, 250 held back."""
    path = tmp_path_factory.mktemp("fit") / "test_502_head"
    import_test_file(engine_data_dir / TEST_502, path, limit=5000)
    return path


@pytest.fixture(scope="module")
def run(bag, tmp_path_factory):
    """A run directory of `h2df plant fit` with the small config (given as YAML)."""
    folder = tmp_path_factory.mktemp("run")
    config = folder / "small.yaml"
    config.write_text("".join(f"{key}: {value}\n" for key, value in SMALL.items()))
    assert cli.main(["plant", "fit", "--data", str(bag), "--config", str(config), "--out", str(folder / "run")]) == 0
    return folder / "run"


@pytest.mark.slow
def test_run_directory_holds_artifact_metrics_config_and_plots(run):
    for name in ("plant/weights.npz", "plant/spec.json", "metrics.json", "config.json", "training.json",
                 "test_timeseries.png", "test_scatter.png", "loss.png"):
        assert (run / name).is_file(), name
    assert json.loads((run / "config.json").read_text()) == {**vars(FitConfig()), **SMALL}
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["samples"] == {"train": 3999, "val": 750, "test": 250}
    assert set(metrics["test"]) == {"imep", "nox", "soot", "mprr"}


@pytest.mark.slow
def test_artifact_carries_scaling_and_provenance(run, bag):
    spec = load_plant(run / "plant").spec
    data = load_dataset(bag)
    np.testing.assert_allclose([s["scale"] for s in spec["outputs"]], data.train_range)
    np.testing.assert_allclose([s["offset"] for s in spec["inputs"]], data.scaling.input_offset)
    assert spec["provenance"]["data_sha256"]["samples"] == data.sha256
    assert TEST_502 in spec["provenance"]["data_sha256"]
    assert spec["provenance"]["config"] == json.loads((run / "config.json").read_text())
    assert spec["provenance"]["seed"] == SMALL["seed"]
    assert spec["metrics"] == json.loads((run / "metrics.json").read_text())
    inputs = data.train.inputs()   # the range a selector keeps its model's actuation in (in_model_range)
    np.testing.assert_allclose(load_plant(run / "plant").fitted_input_range, (inputs.min(axis=0), inputs.max(axis=0)))


@pytest.mark.slow
def test_short_fit_beats_the_training_mean_on_held_back_data(run, bag):
    data = load_dataset(bag)
    constant = np.broadcast_to(data.train.outputs.mean(axis=0), data.test.outputs.shape)
    baseline = fit_metrics(constant, data.test.outputs, data.train_range)
    fitted = json.loads((run / "metrics.json").read_text())["test"]
    assert sum(m["rmspe"] ** 2 for m in fitted.values()) < 0.5 * sum(m["rmspe"] ** 2 for m in baseline.values())
    for name in ("imep", "nox"):   # the outputs the default loss weights most
        assert fitted[name]["rmse"] < 0.5 * baseline[name]["rmse"], name


@pytest.mark.slow
def test_numpy_core_equals_the_torch_network(run, bag):
    """The saved artifact stepped by the NumPy core gives the torch network's outputs and state (both float64)."""
    plant = load_plant(run / "plant")
    network = PlantNetwork().double()
    with np.load(run / "plant" / "weights.npz") as weights:
        network.load_state_dict({key: torch.from_numpy(weights[key]) for key in weights.files})
    data = load_dataset(bag)
    cycles = data.split("val")
    with torch.no_grad():
        scaled, last_state = network(torch.from_numpy(data.scaling.scale_inputs(cycles))[None])
    outputs, states = plant.simulate(cycles.actuation, cycles.imep_prev)
    np.testing.assert_allclose(data.scaling.scale_outputs(outputs), scaled[0].numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(outputs, scaled[0].numpy() * data.scaling.output_scale + data.scaling.output_offset,
                               rtol=1e-9)
    np.testing.assert_allclose(states[-1], last_state[0, 0].numpy(), rtol=0, atol=1e-5)


@pytest.mark.slow
def test_eval_writes_the_metrics_of_the_fit(run, bag, tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert cli.main(["plant", "eval", "--model", str(run / "plant"), "--data", str(bag),
                     "--split", "test", "--json", str(out)]) == 0
    assert "RMSPE" in capsys.readouterr().out
    result = json.loads(out.read_text())
    assert (result["split"], result["samples"]) == ("test", 250)
    fitted = json.loads((run / "metrics.json").read_text())["test"]
    for name, metric in result["metrics"].items():
        assert metric["rmse"] == pytest.approx(fitted[name]["rmse"], rel=1e-12)


@pytest.mark.slow
def test_no_training_window_runs_across_a_gap_in_the_cycles():
    """Cycles 50 to 59 lost: windows of 10 every 2 samples lie wholly before the gap or wholly after it."""
    cycle = np.concatenate([np.arange(0, 50), np.arange(60, 100)])
    starts = window_starts(cycle, window=10, stride=2)
    assert all(np.all(np.diff(cycle[start:start + 10]) == 1) for start in starts)
    np.testing.assert_array_equal(starts, [*range(0, 41, 2), *range(50, 81, 2)])
    np.testing.assert_array_equal(window_starts(np.arange(100), 10, 2), np.arange(0, 91, 2))   # no gap: all of them


def test_a_training_part_without_one_whole_window_is_refused_saying_so(bag):
    data = load_dataset(bag)
    with pytest.raises(ValueError, match="no 5000 consecutive cycles for one window"):
        train_network(data, FitConfig(window=5000, warmup=4), progress=False)


def test_fit_refuses_an_existing_run_directory(run, bag, capsys):
    assert cli.main(["plant", "fit", "--data", str(bag), "--out", str(run)]) == 2
    assert "never overwritten" in capsys.readouterr().err


@pytest.mark.slow
def test_same_seed_gives_the_same_weights(bag):
    data = load_dataset(bag)
    config = FitConfig(max_epochs=2, validate_every=1, batch_windows=128, window=16, warmup=2, stride=16, seed=3)
    first, _ = train_network(data, config, progress=False)
    second, _ = train_network(data, config, progress=False)
    for key, value in first.state_dict().items():
        assert torch.equal(value, second.state_dict()[key]), key


@pytest.mark.parametrize("text, match", [
    ("windw: 10\n", "unknown setting\\(s\\) windw; known: max_epochs"),
    ("window: 8\nwarmup: 8\n", "warmup \\(8\\) must be shorter than window \\(8\\)"),
    ("batch_windows: 0\n", "batch_windows is 0, expected a positive value"),
    ("max_epochs: 2.5\n", "max_epochs is 2.5, expected an integer"),
    ("loss_weights: [1, 2]\n", "loss_weights is \\[1, 2\\], expected 4 positive numbers"),
    ("validate_every: 20\nmax_epochs: 10\n", "training would never be validated"),
    ("- 1\n", "expected a mapping"),
])
def test_bad_configs_say_what_is_wrong(tmp_path, text, match):
    path = tmp_path / "config.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_config(path)


def test_json_config_overrides_the_defaults(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"window": 60, "learning_rate": 1e-3}))
    config = load_config(path)
    assert (config.window, config.learning_rate, config.max_epochs) == (60, 1e-3, 1000)
