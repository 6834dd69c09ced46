"""The dataset reader: aligned samples from any EngineCycle bag, a chronological 80/15/5 split, train-only scaling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from h2df_common.bag import BagWriter
from h2df_common.msgtypes import message_class

from h2df_training.data_files import TEST_502
from h2df_training.data_import import import_test_file
from h2df_training.dataset import load_dataset, read_cycles

ENGINE_CYCLE = "h2df_msgs/msg/EngineCycle"
TOPIC = "/h2df/engine_cycle"


def engine_cycle(k: int, imep: float):
    """A rig-like EngineCycle of cycle ``k``: every actuation and output varies with k."""
    Header = message_class("std_msgs/msg/Header")
    Time = message_class("builtin_interfaces/msg/Time")
    EngineCycle = message_class(ENGINE_CYCLE)
    return EngineCycle(
        header=Header(stamp=Time(sec=k, nanosec=0), frame_id="virtual_rig"), cycle=k, source=EngineCycle.SOURCE_MABX,
        imep_bar=imep, nox_ppm=500.0 + k, soot_mg_m3=0.01 * k, mprr_bar_per_deg=2.0 + 0.1 * k,
        doi_main_ms=0.3 + 0.001 * k, p2m_us=900.0 + k, soi_main_deg=-5 + 0.01 * k, doi_h2_ms=2.0 + 0.01 * k,
        engine_speed_rpm=1500.0, h2_energy_share_pct=math.nan, ca50_deg=math.nan,
        load_request_valid=False, load_request_imep_bar=math.nan, status_flags=0, safety_stop_flags=0)


def write_bag(path, cycles, imep=float, topic=TOPIC):
    """A bag with one EngineCycle per cycle number in ``cycles``; IMEP ``imep(k)``."""
    with BagWriter(path) as bag:
        bag.add_topic(topic, ENGINE_CYCLE)
        for k in cycles:
            bag.write(topic, k * 80_000_000, engine_cycle(k, imep(k)))
    return path


@pytest.fixture(scope="module")
def test_502_dataset(engine_data_dir, tmp_path_factory):
    bag = tmp_path_factory.mktemp("dataset") / "test_502"
    import_test_file(engine_data_dir / TEST_502, bag)
    return load_dataset(bag)


def test_test_502_split_is_chronological_80_15_5(test_502_dataset, test_502):
    data = test_502_dataset
    assert (len(data.train), len(data.val), len(data.test)) == (19912, 3734, 1245)
    assert data.train.cycle[-1] < data.val.cycle[0] and data.val.cycle[-1] < data.test.cycle[0]
    np.testing.assert_array_equal(data.test.cycle, test_502.row[-1245:])   # the last 1,245 samples of the file
    for name in ("train", "val", "test"):
        np.testing.assert_array_equal(data.split("all").cycle[data.rows(name)], data.split(name).cycle)


def test_imep_prev_is_the_previous_messages_imep(test_502_dataset, test_502):
    """The first message gives no sample; every other one pairs with the IMEP of the message before it."""
    everything = test_502_dataset.split("all")
    assert len(everything) == len(test_502) - 1
    np.testing.assert_array_equal(everything.imep_prev, test_502.imep_prev_bar[1:])
    np.testing.assert_array_equal(everything.actuation, test_502.actuation[1:])
    np.testing.assert_array_equal(everything.outputs, test_502.outputs[1:])


def test_scaling_is_fitted_on_the_training_part_only(tmp_path):
    # IMEP grows with the cycle, so validation and test lie above the training range
    data = load_dataset(write_bag(tmp_path / "bag", range(201), imep=lambda k: 1.0 + 0.01 * k))
    assert (len(data.train), len(data.val), len(data.test)) == (160, 30, 10)
    np.testing.assert_array_equal(data.scaling.output_offset, data.train.outputs.min(axis=0))
    np.testing.assert_array_equal(data.train_range, np.ptp(data.train.outputs, axis=0))
    np.testing.assert_array_equal(data.scaling.input_scale, np.ptp(data.train.inputs(), axis=0))
    np.testing.assert_allclose(data.scaling.scale_outputs(data.train.outputs).min(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(data.scaling.scale_outputs(data.train.outputs).max(axis=0), 1.0)
    assert data.scaling.scale_outputs(data.test.outputs)[:, 0].min() > 1.0


def test_a_lost_cycle_gives_no_sample(tmp_path):
    cycles = read_cycles(write_bag(tmp_path / "bag", [0, 1, 2, 4, 5], imep=lambda k: 10.0 * k))
    np.testing.assert_array_equal(cycles.cycle, [1, 2, 5])
    np.testing.assert_array_equal(cycles.imep_prev, [0.0, 10.0, 40.0])


@pytest.mark.parametrize("make_bag, error, match", [
    (lambda p: write_bag(p, range(200), topic="/other"), ValueError, "no h2df_msgs/msg/EngineCycle topic"),
    (lambda p: write_bag(p, range(50)), ValueError, "gives 49 samples .* at least 100"),
    (lambda p: write_bag(p, [0, 1, 1, 2]), ValueError, "cycle 1 appears twice"),
    (lambda p: p, FileNotFoundError, "not a rosbag2 bag"),
])
def test_unusable_bags_say_why(tmp_path, make_bag, error, match):
    with pytest.raises(error, match=match):
        load_dataset(make_bag(tmp_path / "bag"))


def test_constant_signal_in_training_part_is_refused(tmp_path):
    bag = write_bag(tmp_path / "bag", range(200), imep=lambda k: 5.0)
    with pytest.raises(ValueError, match="imep_prev_bar, imep_bar constant over the training part"):
        load_dataset(bag)
