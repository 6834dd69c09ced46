"""The public test file read as aligned samples: filter, one-row alignment, units and P2M."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import scipy.io
from h2df_training import cli
from h2df_training.data_files import TEST_502
from h2df_training.engine_data import OPTIONAL_SIGNALS, LoggedTestNote, read_test_file
from h2df_training.engine_fit import FitConfig, fit_engine


@pytest.fixture(scope="module")
def raw(engine_data_dir):
    with h5py.File(engine_data_dir / TEST_502, "r") as file:
        return {name: data[()].ravel() for name, data in file["Test_502_NoPress"].items()}


def test_filter_keeps_the_excitation_rows_and_drops_the_last(test_502, raw):
    kept = np.flatnonzero((raw["mabx_Control_Mode"] == 2) & (raw["mabx_DOI_H2"] > 0))
    assert len(kept) == 24_893
    assert len(test_502) == 24_892
    np.testing.assert_array_equal(test_502.row, kept[:-1])


def test_fpga_outputs_are_taken_one_row_late(test_502, raw):
    i = 5000
    t, late = test_502.row[i], test_502.row[i + 1]
    assert test_502.outputs[i, 0] == pytest.approx(raw["fpga_lastCycle_IMEP"][late] * 1e-5)
    assert test_502.outputs[i, 3] == pytest.approx(raw["fpga_lastCycle_MPRR"][late] * 1e-5)
    assert test_502.outputs[i, 1] == pytest.approx(raw["can_NOx_NOx"][t])
    assert test_502.outputs[i, 2] == pytest.approx(raw["mabx_SOOT"][t])
    assert test_502.imep_prev_bar[i] == pytest.approx(raw["fpga_lastCycle_IMEP"][t] * 1e-5)
    assert test_502.imep_prev_bar[i + 1] == test_502.outputs[i, 0]


def test_across_a_pause_of_the_excitation_the_outputs_still_come_from_the_next_row_of_the_file(raw, logged_test_copy):
    """Rows 1000 to 1009 of a copy of Test_502's first 2,000 rows fail the filter: the sample of row 999 takes its
    IMEP and MPRR from row 1000, which answered it, not from row 1010, the next kept one."""
    def pause(signals):
        signals["mabx_Control_Mode"][1000:1010] = 0

    cycles = read_test_file(logged_test_copy(2000, pause))
    assert 999 in cycles.row and not set(range(1000, 1010)) & set(cycles.row)
    i = int(np.flatnonzero(cycles.row == 999)[0])
    assert cycles.outputs[i, 0] == pytest.approx(raw["fpga_lastCycle_IMEP"][1000] * 1e-5)
    assert cycles.outputs[i, 3] == pytest.approx(raw["fpga_lastCycle_MPRR"][1000] * 1e-5)
    assert cycles.row[i + 1] == 1010
    assert cycles.imep_prev_bar[i + 1] == pytest.approx(raw["fpga_lastCycle_IMEP"][1010] * 1e-5)


def test_p2m_is_computed_from_the_timings_and_close_to_the_logged_one(test_502, raw):
    logged = raw["mabx_P2M"][test_502.row]
    assert np.mean(test_502.actuation[:, 1] - logged) == pytest.approx(-7.5, abs=0.5)
    assert not np.allclose(test_502.actuation[:, 1], logged)


def test_units_are_those_of_the_messages(test_502):
    doi_main, _, _, doi_h2 = np.median(test_502.actuation, axis=0)
    imep, nox, soot, mprr = np.median(test_502.outputs, axis=0)
    assert 0.2 < doi_main < 0.5 and 2.0 < doi_h2 < 4.0          # ms
    assert 4.0 < imep < 10.0 and 100 < nox < 1500                # bar, ppm
    assert 0.05 < soot < 1.0 and 1.0 < mprr < 15.0               # mg/m^3, bar/deg


@pytest.mark.parametrize("content, message", [
    (b"not a mat file", "not a MATLAB v5/v7 .mat file .*expected a logged test, MATLAB v7.3 or v5/v7"),
    (b"MATLAB 5.0 MAT-file" + bytes(200), "not a MATLAB v5/v7 .mat file"),
    (None, "does not exist")])
def test_bad_files_say_what_is_wrong(tmp_path, content, message):
    path = tmp_path / "Test_999.mat"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        read_test_file(path)


def test_a_file_without_a_signal_names_it(tmp_path):
    path = tmp_path / "Test_998.mat"
    with h5py.File(path, "w") as file:
        file.create_group("Test_998").create_dataset("mabx_DOImain", data=np.zeros((10, 1)))
    with pytest.raises(ValueError, match="signal 'mabx_SOImain' missing"):
        read_test_file(path)


def test_a_logged_test_saved_by_matlab_as_v7_reads_as_the_v73_file(raw, logged_test_copy, tmp_path):
    """MATLAB's default ``save`` writes v7 (not HDF5): the same first 3,000 rows of Test_502, once per format, give
    the same samples; a variable beside the test's struct is not read."""
    v73 = logged_test_copy(3000, lambda signals: None)
    v7 = tmp_path / "Test_996.mat"
    with h5py.File(v73, "r") as file:
        scipy.io.savemat(v7, {"Test_996": {name: data[()] for name, data in file["Test_997"].items()},
                              "note": "saved with the whole workspace"})
    expected, read = read_test_file(v73), read_test_file(v7)
    assert len(read) == len(expected) > 2800
    for field in ("actuation", "outputs", "imep_prev_bar", "row", "safety_stop_level1"):
        np.testing.assert_array_equal(getattr(read, field), getattr(expected, field))


def test_a_v7_file_without_a_signal_names_it(tmp_path):
    path = tmp_path / "Test_995.mat"
    scipy.io.savemat(path, {"Test_995": {"mabx_DOImain": np.zeros((10, 1))}})
    with pytest.raises(ValueError, match="signal 'mabx_SOImain' missing from struct 'Test_995'"):
        read_test_file(path)


def test_a_test_without_the_optional_context_signals_reads_saying_what_stands_in(raw, logged_test_copy, tmp_path):
    """The public training code reads neither the logged P2M, the MABX's engine speed, the hydrogen share nor
    CA50: a test without them imports (the speed from the FPGA's, the others not measured), and only the virtual
    engine's fit, which needs the share and CA50, refuses it."""
    def without_context(signals):
        for name in OPTIONAL_SIGNALS:
            del signals[name]

    with pytest.warns(LoggedTestNote) as notes:
        cycles = read_test_file(logged_test_copy(3000, without_context))
    assert len(notes) == 3 and all("not logged" in str(note.message) for note in notes)
    assert len(cycles.corrections) == 3
    np.testing.assert_array_equal(cycles.engine_speed_rpm, raw["fpga_lastCycle_engine_speed"][cycles.row])
    assert np.isnan(cycles.h2_energy_share_pct).all() and np.isnan(cycles.ca50_deg).all()
    expected = read_test_file(logged_test_copy(3000, lambda signals: None))
    np.testing.assert_array_equal(cycles.actuation, expected.actuation)   # P2M is computed from the timings
    np.testing.assert_array_equal(cycles.outputs, expected.outputs)
    with pytest.raises(ValueError, match=r"no hydrogen share \(mabx_H2_Energy_Percent\) in its training part"):
        fit_engine(cycles, FitConfig())
    out = tmp_path / "eval.json"   # the engine's evaluation leaves out what the test does not log, in valid JSON
    with pytest.warns(LoggedTestNote):
        assert cli.main(["engine", "eval", "--data-file", str(logged_test_copy(3000, without_context)), "--json",
                         str(out)]) == 0
    result = json.loads(out.read_text(), parse_constant=lambda constant: pytest.fail(f"{constant} in the JSON"))
    assert "h2_energy_share_pct_rmse" not in result and result["deterministic"]["imep"]["rmse"] > 0.0
