"""`h2df data import`: a logged test-bench file becomes a bag of EngineCycle messages, aligned as the README says."""

from __future__ import annotations

import hashlib
import warnings

import h5py
import numpy as np
import pytest
from h2df_common.bag import bag_custom_data, read_messages
from h2df_common.msgtypes import message_class
from h2df_common.signals import ACTUATOR_FIELDS, CYCLE_TIME_S, OUTPUT_FIELDS

from h2df_training import cli
from h2df_training.data_files import TEST_502
from h2df_training.data_import import import_test_file
from h2df_training.engine_data import ALIGNMENT, ROW_FILTER, LoggedTestNote, p2m_from_timings_us

SLICE = 600
EngineCycle = message_class("h2df_msgs/msg/EngineCycle")


@pytest.fixture(scope="module")
def sliced_bag(engine_data_dir, tmp_path_factory):
    """The first SLICE samples of Test_502 imported into a bag; (bag path, its messages in order)."""
    bag = tmp_path_factory.mktemp("import") / "test_502"
    assert import_test_file(engine_data_dir / TEST_502, bag, limit=SLICE) == SLICE
    return bag, [message for _, _, message in read_messages(bag)]


def test_round_trip_equals_the_aligned_file(sliced_bag, test_502):
    bag, messages = sliced_bag
    assert len(messages) == SLICE
    np.testing.assert_array_equal([[getattr(m, f) for f in ACTUATOR_FIELDS] for m in messages],
                                  test_502.actuation[:SLICE])
    np.testing.assert_array_equal([[getattr(m, f) for f in OUTPUT_FIELDS] for m in messages],
                                  test_502.outputs[:SLICE])
    np.testing.assert_array_equal([m.cycle for m in messages], test_502.row[:SLICE])
    np.testing.assert_array_equal([m.engine_speed_rpm for m in messages], test_502.engine_speed_rpm[:SLICE])
    np.testing.assert_array_equal([m.ca50_deg for m in messages], test_502.ca50_deg[:SLICE])
    assert {m.source for m in messages} == {EngineCycle.SOURCE_IMPORT}
    assert {m.status_flags for m in messages} == {EngineCycle.STATUS_EXCITATION_ACTIVE}
    stop_bits = np.array([m.safety_stop_flags for m in messages])
    np.testing.assert_array_equal(stop_bits & EngineCycle.SAFETY_STOP_LEVEL1 > 0, test_502.safety_stop_level1[:SLICE])
    np.testing.assert_array_equal(stop_bits & EngineCycle.SAFETY_STOP_LEVEL2 > 0, test_502.safety_stop_level2[:SLICE])


def test_stamps_follow_the_cycle_time(sliced_bag):
    _, messages = sliced_bag
    for m in messages[:3] + messages[-3:]:
        stamp_s = m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
        assert stamp_s == pytest.approx((m.cycle + 1) * CYCLE_TIME_S, abs=1e-9)
        assert m.header.frame_id == "Test_502_NoPress"


def test_metadata_states_source_filter_and_alignment(sliced_bag, engine_data_dir):
    bag, _ = sliced_bag
    custom = bag_custom_data(bag)
    assert custom["source_file"] == TEST_502
    assert custom["source_sha256"] == hashlib.sha256((engine_data_dir / TEST_502).read_bytes()).hexdigest()
    assert custom["row_filter"] == ROW_FILTER
    assert custom["alignment"] == ALIGNMENT
    assert "corrections" not in custom   # the public file is read as it is


def test_a_test_that_logs_mprr_in_tenths_is_imported_corrected_saying_so(logged_test_copy, tmp_path):
    """Test_480_to_481_conc.mat of the public data logs MPRR in tenths (its training code multiplies it by 10):
    the same rows of Test_502 with MPRR a tenth import to the same MPRR, with a note and the correction on record."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", LoggedTestNote)   # the public file's rows: nothing to correct
        assert cli.main(["data", "import", str(logged_test_copy(3000, lambda signals: None)), "--out",
                         str(tmp_path / "a")]) == 0
    expected = {m.cycle: m.mprr_bar_per_deg for _, _, m in read_messages(tmp_path / "a")}

    def tenths(signals):
        signals["fpga_lastCycle_MPRR"] /= 10.0

    with pytest.warns(LoggedTestNote, match=r"Test_997\.mat: MPRR multiplied by 10: its median, 0\.\d+ bar/deg"):
        assert cli.main(["data", "import", str(logged_test_copy(3000, tenths)), "--out", str(tmp_path / "b")]) == 0
    read = {m.cycle: m.mprr_bar_per_deg for _, _, m in read_messages(tmp_path / "b")}
    assert read.keys() == expected.keys()
    np.testing.assert_allclose(list(read.values()), list(expected.values()), rtol=1e-12)
    assert bag_custom_data(tmp_path / "b")["corrections"].startswith("MPRR multiplied by 10")


def test_a_raw_row_lands_in_the_right_fields(sliced_bag, engine_data_dir):
    """Row t of the file: inputs, NOx and soot of row t, IMEP and MPRR of row t+1 (the FPGA logs one row late).

    P2M is computed from the injection timings of row t, as the public training code does.
    """
    _, messages = sliced_bag
    message = messages[200]
    t = message.cycle
    with h5py.File(engine_data_dir / TEST_502, "r") as file:
        raw = {name: data[()].ravel() for name, data in file["Test_502_NoPress"].items()}
    assert raw["mabx_Control_Mode"][t] == 2 and raw["mabx_DOI_H2"][t] > 0
    assert message.doi_main_ms == pytest.approx(raw["mabx_DOImain"][t] * 1e3)
    assert message.p2m_us == pytest.approx(p2m_from_timings_us(
        raw["mabx_SOIpre"][t], raw["mabx_SOImain"][t], raw["mabx_DOIpre"][t], raw["fpga_lastCycle_engine_speed"][t]))
    assert message.soi_main_deg == pytest.approx(raw["mabx_SOImain"][t])
    assert message.doi_h2_ms == pytest.approx(raw["mabx_DOI_H2"][t] * 1e3)
    assert message.nox_ppm == pytest.approx(raw["can_NOx_NOx"][t])
    assert message.soot_mg_m3 == pytest.approx(raw["mabx_SOOT"][t])
    assert message.imep_bar == pytest.approx(raw["fpga_lastCycle_IMEP"][t + 1] * 1e-5)
    assert message.mprr_bar_per_deg == pytest.approx(raw["fpga_lastCycle_MPRR"][t + 1] * 1e-5)
    assert messages[199].imep_bar == pytest.approx(raw["fpga_lastCycle_IMEP"][t] * 1e-5)   # the previous IMEP


def test_refuses_to_overwrite(sliced_bag, engine_data_dir):
    bag, _ = sliced_bag
    with pytest.raises(FileExistsError, match="exists; choose a new bag directory"):
        import_test_file(engine_data_dir / TEST_502, bag)


def write_hdf5(path, groups):
    """A MATLAB-v7.3-like file: ``groups`` maps group name -> {signal: values}."""
    with h5py.File(path, "w") as file:
        for name, signals in groups.items():
            group = file.create_group(name)
            for signal, values in signals.items():
                group[signal] = np.asarray(values, float).reshape(-1, 1)


@pytest.mark.parametrize("make_file, match", [
    (lambda p: p.write_text("not hdf5"), "not a MATLAB v5/v7 .mat file .*MATLAB v7.3 or v5/v7"),
    (lambda p: write_hdf5(p, {"Test_1": {"mabx_DOImain": [1, 2]}}), "signal 'mabx_SOImain' missing"),
    (lambda p: write_hdf5(p, {"Test_1": {"a": [1]}, "Test_2": {"a": [1]}}), "expected one test group"),
])
def test_bad_files_say_what_is_wrong(tmp_path, make_file, match):
    source = tmp_path / "bad.mat"
    make_file(source)
    with pytest.raises(ValueError, match=match):
        import_test_file(source, tmp_path / "bag")
    assert not (tmp_path / "bag").exists()


def test_cli_imports_and_reports_errors_in_one_line(engine_data_dir, tmp_path, capsys):
    assert cli.main(["data", "import", str(tmp_path / "missing.mat"), "--out", str(tmp_path / "a")]) == 2
    assert "missing.mat does not exist" in capsys.readouterr().err
    (tmp_path / "text.mat").write_text("text")
    assert cli.main(["data", "import", str(tmp_path / "text.mat"), "--out", str(tmp_path / "b")]) == 2
    assert "not a MATLAB v5/v7 .mat file" in capsys.readouterr().err
    assert cli.main(["data", "import", str(engine_data_dir / TEST_502), "--out", str(tmp_path / "c")]) == 0
    assert "wrote 24892 engine cycles" in capsys.readouterr().out
    assert cli.main(["data", "import", str(engine_data_dir / TEST_502), "--out", str(tmp_path / "c")]) == 2
    assert "exists" in capsys.readouterr().err
