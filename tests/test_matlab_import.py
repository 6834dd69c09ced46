"""The published MATLAB model imported as a plant artifact reproduces the data README's numeric check."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io
from h2df_plant.gru import GruPlant, load_plant
from h2df_common.signals import ACTUATORS, OUTPUTS

from h2df_training import cli
from h2df_training.data_files import TEST_502
from h2df_training.matlab_model import evaluate_on_test_file, import_matlab_model, read_par

PAR_0271 = "Par_2024_0008_0008_0271.mat"
PAR_0282 = "Par_2024_0008_0008_0282.mat"
NORMALISATION = "2024_480_to_507_GRU_normalized_post.mat"
README_RMSE = {"imep": 0.137, "nox": 26.8, "soot": 0.103, "mprr": 1.12}
"""The data README's check: the 0271 model over all of Test_502, from a zero state, measured previous IMEP fed in."""


@pytest.fixture(scope="module")
def model_dir(engine_data_dir):
    return engine_data_dir / "matlab_reference_model"


@pytest.fixture(scope="module")
def imported(model_dir):
    """(weights, spec) of the 0271 model."""
    return import_matlab_model(model_dir / PAR_0271, model_dir / NORMALISATION)


@pytest.fixture(scope="module")
def metrics(imported, engine_data_dir):
    return evaluate_on_test_file(GruPlant(*imported), engine_data_dir / TEST_502)


def matlab_step(par, x_scaled, h):
    """One step of the published model exactly as the public MATLAB code (dyn_H2DF_GRU.m) writes it."""
    def relu(v):
        return np.maximum(0.0, v)

    def logistic(v):
        return 1.0 / (1.0 + np.exp(-v))

    a = relu(par.WFc3 @ relu(par.WFc2 @ relu(par.WFc1 @ x_scaled + par.bFc1) + par.bFc2) + par.bFc3)
    z = logistic(par.wz @ a + par.Rz @ h + par.bz)
    r = logistic(par.wr @ a + par.Rr @ h + par.br)
    h_candidate = np.tanh(par.wh @ a + r * (par.Rh @ h) + par.bh)
    h_next = z * h + (1 - z) * h_candidate
    return par.WFc6 @ relu(par.WFc5 @ relu(par.WFc4 @ h_next + par.bFc4) + par.bFc5) + par.bFc6, h_next


def test_plant_equals_the_published_layer_equations(model_dir, imported, test_502):
    par = scipy.io.loadmat(model_dir / PAR_0271, squeeze_me=True, struct_as_record=False)["Par"]
    norm = scipy.io.loadmat(model_dir / NORMALISATION, squeeze_me=True)
    assert list(norm["label"]) == ["imep", "nox", "soot", "mprr", "doi_main", "p2m", "soi_main", "doi_h2", "imep_old"]
    mean, std = norm["mean"].astype(float), norm["std"].astype(float)
    to_file_units = np.array([1e-3, 1.0, 1.0, 1e-3, 1e5])                # ms, us, deg, ms, bar -> s, us, deg, s, Pa
    to_message_units = np.array([1e-5, 1.0, 1.0, 1e-5])                  # Pa, ppm, mg/m^3, Pa/deg -> bar, ..., bar/deg
    plant = GruPlant(*imported)
    h = h_matlab = np.zeros(8)
    for k in range(100):
        x_file = np.append(test_502.actuation[k], test_502.imep_prev_bar[k]) * to_file_units
        y_scaled, h_matlab = matlab_step(par, (x_file - mean[4:]) / std[4:], h_matlab)
        y, h = plant.step(test_502.actuation[k], test_502.imep_prev_bar[k], h)
        np.testing.assert_allclose(h, h_matlab, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(y, (y_scaled * std[:4] + mean[:4]) * to_message_units, rtol=1e-9)


def test_reproduces_the_readme_rmse_within_1_percent(metrics):
    assert metrics["samples"]["all"] == 24_892
    for name, rmse in README_RMSE.items():
        assert metrics["all"][name]["rmse"] == pytest.approx(rmse, rel=0.01), name


def test_a_logged_test_with_sensor_dropouts_is_scored_on_the_samples_it_measured(imported, logged_test_copy):
    """NOx missing in 20 cycles and IMEP in one of a copy of Test_502's first 8,000 rows: the open-loop run goes
    on over the other samples (a NaN input would end it) and every figure is finite."""
    def dropouts(signals):
        signals["can_NOx_NOx"][3000:3020] = np.nan
        signals["fpga_lastCycle_IMEP"][5000] = np.nan

    metrics = evaluate_on_test_file(GruPlant(*imported), logged_test_copy(8000, dropouts))
    # 7,894 aligned samples (rows 105 to 7998 pass the filter); row 4999 lacks its IMEP (row 5000's), row 5000 its
    # previous IMEP
    assert metrics["samples"]["all"] == 7894 - 20 - 2
    for part in ("all", "test"):
        assert all(np.isfinite(m["rmse"]) and m["rmspe"] < 10.0 for m in metrics[part].values()), metrics[part]


def test_scaling_in_message_units_is_the_published_scaling(imported):
    _, spec = imported
    for signal, entry in zip((*ACTUATORS, *OUTPUTS), spec["inputs"][:4] + spec["outputs"]):
        assert entry["name"] == signal.name
        assert (entry["offset"], entry["scale"]) == pytest.approx((signal.scale_mean, signal.scale_std), rel=1e-6)
    assert (spec["inputs"][4]["offset"], spec["inputs"][4]["scale"]) == (spec["outputs"][0]["offset"],
                                                                         spec["outputs"][0]["scale"])
    assert GruPlant(*imported).fitted_input_range is None   # mean and std: not the range it was trained on


def test_model_without_imep_feedback_ignores_the_previous_imep(model_dir):
    plant = GruPlant(*import_matlab_model(model_dir / PAR_0282, model_dir / NORMALISATION))
    assert not plant.weights["fc1.weight"][:, 4].any()
    u = np.array([0.3, 900.0, 0.0, 3.0])
    np.testing.assert_array_equal(plant.step(u, 4.0, plant.initial_state())[0],
                                  plant.step(u, 9.0, plant.initial_state())[0])


@pytest.mark.parametrize("drop, message", [("Rh", r"Par lacks the field\(s\) Rh"),
                                           ("WFc2", r"Par lacks the field\(s\) WFc2")])
def test_par_without_a_field_is_refused(model_dir, tmp_path, drop, message):
    par = scipy.io.loadmat(model_dir / PAR_0271, squeeze_me=True, struct_as_record=False)["Par"]
    broken = tmp_path / "Par_broken.mat"
    scipy.io.savemat(broken, {"Par": {f: getattr(par, f) for f in par._fieldnames if f != drop}})
    with pytest.raises(ValueError, match=message):
        read_par(broken)


def test_par_of_another_size_is_refused(model_dir, tmp_path):
    par = scipy.io.loadmat(model_dir / PAR_0271, squeeze_me=True, struct_as_record=False)["Par"]
    broken = tmp_path / "Par_wide.mat"
    scipy.io.savemat(broken, {"Par": {f: getattr(par, f) for f in par._fieldnames} | {"Rz": np.zeros((16, 16))}})
    with pytest.raises(ValueError, match=r"Par\.Rz has shape \(16, 16\), expected \(8, 8\)"):
        read_par(broken)


@pytest.mark.parametrize("junk", [b"not matlab" * 20, b"short", b"MATLAB 5.0 MAT-file"],
                         ids=["text", "short", "header"])
def test_not_a_mat_file_is_refused(tmp_path, junk):
    path = tmp_path / "Par_junk.mat"
    path.write_bytes(junk)
    with pytest.raises(ValueError, match="not a MATLAB v5/v7 .mat file .*expected a published model Par_"):
        read_par(path)


def test_cli_writes_a_loadable_artifact_and_refuses_to_overwrite(model_dir, engine_data_dir, tmp_path, capsys):
    out = tmp_path / "plant_0271"
    argv = ["plant", "import-matlab", str(model_dir / PAR_0271), str(model_dir / NORMALISATION), "--out", str(out),
            "--test-file", str(engine_data_dir / TEST_502)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "imep" in printed and "1245 samples" in printed

    spec = load_plant(out).spec
    assert set(spec["provenance"]["data_sha256"]) == {PAR_0271, NORMALISATION}
    assert all(len(digest) == 64 for digest in spec["provenance"]["data_sha256"].values())
    assert spec["metrics"]["all"]["imep"]["rmse"] == pytest.approx(README_RMSE["imep"], rel=0.01)

    assert cli.main(argv) == 2
    assert "exists" in capsys.readouterr().err
