"""System identification: the excitation's holds and range stop, a short run over UDP with the virtual MABX whose
bag the dataset reader (and so `h2df plant fit`) takes, its cycles on the graph's topics while it runs, and a
silent MABX."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from h2df_common import signals
from h2df_common.bag import bag_custom_data, read_messages
from h2df_common.graph import CYCLE_QOS, DIAGNOSTICS_TOPIC
from h2df_common.topics import ACTUATION_TOPIC, ENGINE_CYCLE_TOPIC
from h2df_mabx_bridge.bridge_node import DIAGNOSTIC_NAME
from h2df_msgs.msg import Actuation, EngineCycle
from h2df_training.dataset import load_dataset
from h2df_training.excitation import Excitation, ExcitationConfig
from h2df_training.sysid import SysidConfig, run_sysid
from ros_processes import H2DF, free_udp_port, wait_until

QUIET = np.array([5.0, 500.0, 0.3, 4.0])   # outputs well inside every limit


def test_holds_last_about_the_configured_mean_and_stay_in_bounds():
    excitation = Excitation(ExcitationConfig(mean_hold_cycles=19.0), seed=3)
    levels = np.array([excitation.next_actuation(QUIET)[0] for _ in range(20_000)])
    changes = np.flatnonzero(np.any(np.diff(levels, axis=0) != 0, axis=1))
    assert np.mean(np.diff(changes)) == pytest.approx(19.0, rel=0.05)
    assert np.all(levels >= signals.ACTUATOR_LOWER) and np.all(levels <= signals.ACTUATOR_UPPER)
    assert np.all(np.ptp(levels, axis=0) > 0.9 * (signals.ACTUATOR_UPPER - signals.ACTUATOR_LOWER))


def test_range_stop_backs_off_to_the_base_calibration_then_resumes():
    config = ExcitationConfig(backoff_cycles=10)
    excitation = Excitation(config, seed=1)
    for _ in range(30):
        excitation.next_actuation(QUIET)
    too_much_nox = QUIET.copy()
    too_much_nox[1] = signals.output("nox").soft_limit + 1.0
    u, stopped = excitation.next_actuation(too_much_nox)
    assert stopped and excitation.range_stops == 1
    backoff = [excitation.next_actuation(QUIET)[0] for _ in range(config.backoff_cycles - 1)]
    for level in [u, *backoff]:
        np.testing.assert_array_equal(level, signals.BASE_CALIBRATION)
    assert not np.array_equal(excitation.next_actuation(QUIET)[0], signals.BASE_CALIBRATION)


@pytest.mark.parametrize("lower, message", [((0.1, 430.0, -10.0, 1.5), "leaves the actuator bounds"),
                                            ((0.3, 1500.0, 0.0, 2.0), "lower <= upper")])
def test_a_bad_excitation_range_is_refused(lower, message):
    with pytest.raises(ValueError, match=message):
        Excitation(ExcitationConfig(lower=lower))


@pytest.fixture(scope="module")
def sysid_bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("sysid") / "bag"
    summary = run_sysid(SysidConfig(cycles=300, seed=5), out)
    return out, summary


@pytest.mark.graph
def test_every_cycle_is_recorded_and_answered(sysid_bag):
    bag, summary = sysid_bag
    assert summary["cycles"] == 300 and summary["gaps"] == 0
    cycles = [m for _, _, m in read_messages(bag, [ENGINE_CYCLE_TOPIC])]
    commands = {m.cycle: m for _, _, m in read_messages(bag, [ACTUATION_TOPIC])}
    assert [c.cycle for c in cycles] == list(range(cycles[0].cycle, cycles[0].cycle + 300))
    assert all(commands[c.cycle + 1].answers_cycle == c.cycle for c in cycles)
    # After the first command the virtual MABX applies exactly what was sent, cycle by cycle.
    for c in cycles[1:]:
        np.testing.assert_allclose([getattr(c, f) for f in signals.ACTUATOR_FIELDS],
                                   [getattr(commands[c.cycle], f) for f in signals.ACTUATOR_FIELDS])
    assert json.loads(bag_custom_data(bag)["summary"])["cycles"] == 300


@pytest.mark.graph
def test_the_dataset_reader_takes_the_sysid_bag(sysid_bag):
    dataset = load_dataset(sysid_bag[0])
    assert len(dataset.train) + len(dataset.val) + len(dataset.test) == 299   # the first cycle has no previous IMEP
    assert np.all(np.isfinite(dataset.train.outputs))


@pytest.mark.graph
def test_plant_fit_takes_the_sysid_bag(sysid_bag, tmp_path):
    from h2df_plant.gru import load_plant
    from h2df_training.plant_fit import FitConfig, fit_plant

    config = FitConfig(max_epochs=2, validate_every=1, batch_windows=32, window=16, warmup=2, stride=8, seed=1)
    metrics = fit_plant(sysid_bag[0], config, tmp_path / "fit", progress=False)
    assert set(metrics["test"]) == set(signals.OUTPUT_NAMES)
    assert load_plant(tmp_path / "fit" / "plant").spec["provenance"]["seed"] == 1


@pytest.mark.graph
def test_an_existing_bag_is_never_overwritten(sysid_bag):
    with pytest.raises(FileExistsError, match="never overwritten"):
        run_sysid(SysidConfig(cycles=10), sysid_bag[0])


@pytest.mark.graph
def test_a_silent_mabx_stops_the_run_saying_what_to_check(tmp_path):
    local_port = free_udp_port()
    config = SysidConfig(cycles=10, mabx_address="127.0.0.1", mabx_port=free_udp_port(), local_port=local_port,
                         stall_timeout_s=1.0)
    with pytest.raises(TimeoutError, match=f"after 0 cycles .*does it send to 127.0.0.1:{local_port}"):
        run_sysid(config, tmp_path / "bag")
    assert list(read_messages(tmp_path / "bag", [ENGINE_CYCLE_TOPIC])) == []   # the bag is closed, and readable


@pytest.mark.graph
def test_an_address_this_computer_cannot_receive_on_is_refused_before_a_bag_is_made(tmp_path):
    config = SysidConfig(cycles=10, mabx_address="127.0.0.1", local_address="192.0.2.1")   # TEST-NET-1: not here
    with pytest.raises(ValueError, match="cannot receive on 192.0.2.1"):
        run_sysid(config, tmp_path / "bag")
    assert not (tmp_path / "bag").exists()


@pytest.mark.graph
def test_a_running_sysid_shows_its_cycles_commands_and_link_on_the_graph(tmp_path):
    # what a live view or `ros2 topic echo` sees of `h2df rig sysid` while it records
    rclpy.init()
    try:
        node = rclpy.create_node("test_sysid_listener")
        cycles, commands, links = [], {}, []
        node.create_subscription(EngineCycle, ENGINE_CYCLE_TOPIC, cycles.append, CYCLE_QOS)
        node.create_subscription(Actuation, ACTUATION_TOPIC, lambda a: commands.setdefault(a.answers_cycle, a),
                                 CYCLE_QOS)
        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, lambda array: links.extend(
            status for status in array.status if status.name == DIAGNOSTIC_NAME), 10)
        def drained() -> bool:   # nothing more arrived in a spin: what the run published is taken
            before = len(cycles) + len(commands) + len(links)
            rclpy.spin_once(node, timeout_sec=0.2)
            return len(cycles) + len(commands) + len(links) == before

        with subprocess.Popen([H2DF, "rig", "sysid", "--cycles", "10000", "--out", str(tmp_path / "bag")],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) as sysid:
            while sysid.poll() is None:
                rclpy.spin_once(node, timeout_sec=0.05)
            output = sysid.stdout.read()
        wait_until(drained, 10.0)
        assert sysid.returncode == 0, output
        assert cycles and links, output
        assert {v.key: v.value for v in links[-1].values}["accepted"] == "10000"   # the link's last status
        assert all(commands[c.cycle].cycle == c.cycle + 1 for c in cycles[:-1] if c.cycle in commands)
        assert len(commands) >= len(cycles) - 1
    finally:
        rclpy.try_shutdown()
