"""The recorder: a bag closed by SIGINT or SIGTERM holds every published cycle and reads with rosbags and the mcap
library; after SIGKILL it still reads and lacks at most the last second; it tells the graph whom it hears and what it
made safe; an existing bag is never overwritten.
Also the bag writer's flush and recovery on their own, with the file states a killed writer leaves."""

from __future__ import annotations

import re
import shutil
import signal
import time

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from h2df_common.bag import BagWriter, bag_message_counts, read_messages, recover_bag
from h2df_common.msgtypes import message_class
from h2df_common.diagnostics import values_of
from h2df_common.recorder_status import DIAGNOSTIC_NAME, RecorderStatus
from h2df_common.topics import (ACTUATION_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, MESSAGE_TYPES, REFERENCE_TOPIC,
                               resolved)
from h2df_common.yaml12 import read_yaml_file
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from ros_processes import ros_run, wait_until

CYCLES = 60
ENGINE_CYCLE = resolved(ENGINE_CYCLE_TOPIC)
"""The engine cycles' topic as the bag and the recorder's status name it (the root namespace)."""
LOCKSTEP = {"clock": "lockstep", "deadline_s": 0.02}   # no actuation arrives: the plant holds and runs at ~50 cycles/s


def rosbags_cycles(bag) -> list[int]:
    """Cycle counters of the bag's EngineCycle messages, read with rosbags (h2df_common.bag)."""
    return [m.cycle for _, _, m in read_messages(bag, [ENGINE_CYCLE_TOPIC])]


def mcap_read(bag, topic: str = ENGINE_CYCLE_TOPIC):
    """(decoded messages of ``topic``, whether the file has an indexed summary), read with the mcap library."""
    with open(next(bag.glob("*.mcap")), "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        messages = [m for _, _, _, m in reader.iter_decoded_messages(topics=[resolved(topic)])]
        return messages, reader.get_summary() is not None


def engine_cycle_counts(bag) -> int:
    """EngineCycle messages in the bag as of its last flush (0 before metadata.yaml exists)."""
    return bag_message_counts(bag, [ENGINE_CYCLE_TOPIC])[ENGINE_CYCLE_TOPIC] if (bag / "metadata.yaml").is_file() else 0


@pytest.mark.graph
@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_stopped_recorder_closes_a_bag_with_every_cycle(stop_signal, plant_dir, tmp_path):
    bag = tmp_path / "bag"
    with ros_run("h2df_bringup", "recorder_node", {"run_dir": str(tmp_path)}, tmp_path) as recorder:
        with ros_run("h2df_plant", "plant_node", {"plant": str(plant_dir), "n_cycles": CYCLES, **LOCKSTEP},
                     tmp_path) as plant:
            assert wait_until(lambda: plant.poll() is not None, 60.0), (tmp_path / "plant_node.log").read_text()
        assert wait_until(lambda: engine_cycle_counts(bag) == CYCLES, 10.0)
        recorder.send_signal(stop_signal)
        assert recorder.wait(10.0) == 0
    assert "closed the bag" in (tmp_path / "recorder_node.log").read_text()

    assert rosbags_cycles(bag) == list(range(CYCLES))
    messages, indexed = mcap_read(bag)
    assert indexed and [m.cycle for m in messages] == list(range(CYCLES))
    assert set(bag_message_counts(bag, MESSAGE_TYPES)) == set(MESSAGE_TYPES)   # every topic, even unpublished
    diagnostics = mcap_read(bag, DIAGNOSTICS_TOPIC)[0]
    assert any(status.name == "h2df_plant: plant" for m in diagnostics for status in m.status)


@pytest.mark.graph
def test_killed_recorder_leaves_a_readable_bag_that_lacks_at_most_the_last_second(plant_dir, tmp_path):
    bag = tmp_path / "bag"
    with ros_run("h2df_plant", "plant_node", {"plant": str(plant_dir), "n_cycles": 3000, **LOCKSTEP}, tmp_path):
        with ros_run("h2df_bringup", "recorder_node", {"run_dir": str(tmp_path)}, tmp_path) as recorder:
            assert wait_until(lambda: engine_cycle_counts(bag) >= CYCLES, 30.0)
            time.sleep(0.7)   # somewhere between two flushes
            killed_ns = time.time_ns()
            recorder.send_signal(signal.SIGKILL)
            recorder.wait(10.0)

    cycles = [m for _, _, m in read_messages(bag, [ENGINE_CYCLE_TOPIC])]   # rosbags, without any recovery
    assert [c.cycle for c in cycles] == list(range(len(cycles))) and len(cycles) >= CYCLES
    last_published_ns = cycles[-1].header.stamp.sec * 10**9 + cycles[-1].header.stamp.nanosec
    assert killed_ns - last_published_ns <= 1.0e9   # every cycle published until 1 s before the kill is there
    messages, indexed = mcap_read(bag)
    assert not indexed and [m.cycle for m in messages] == [c.cycle for c in cycles]
    assert engine_cycle_counts(bag) <= len(cycles)   # metadata.yaml never claims more
    assert recover_bag(bag) == 0   # nothing torn: recovery leaves the bag as it is


@pytest.mark.graph
def test_the_recorder_says_whom_it_hears_and_what_it_made_safe(plant_dir, tmp_path):
    """On /diagnostics: the publishers each subscription matched, and the messages as of its last flush; the bag
    names each topic's offered QoS profiles and the ROS distribution, as the ROS 2 recorder writes them."""
    rclpy.init()
    node = rclpy.create_node("test_recorder_status")
    statuses: list[RecorderStatus] = []
    node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, lambda array: statuses.append(
        RecorderStatus.from_values(values_of(array))) if array.status[0].name == DIAGNOSTIC_NAME else None, 50)
    spin = lambda: rclpy.spin_once(node, timeout_sec=0.05)  # noqa: E731
    try:
        with ros_run("h2df_bringup", "recorder_node", {"run_dir": str(tmp_path)}, tmp_path):
            assert wait_until(lambda: statuses, 30.0, spin)
            assert statuses[-1].matched[ENGINE_CYCLE] == 0 and statuses[-1].recorded[ENGINE_CYCLE] == 0
            with ros_run("h2df_plant", "plant_node", {"plant": str(plant_dir), "n_cycles": CYCLES, **LOCKSTEP},
                         tmp_path) as plant:
                assert wait_until(lambda: plant.poll() is not None, 60.0, spin)
            assert wait_until(lambda: statuses[-1].recorded[ENGINE_CYCLE] == CYCLES, 10.0, spin)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    assert any(status.matched[ENGINE_CYCLE] == 1 for status in statuses)
    assert set(statuses[-1].recorded) == {resolved(topic) for topic in MESSAGE_TYPES}   # as in the bag
    metadata = read_yaml_file(tmp_path / "bag" / "metadata.yaml")["rosbag2_bagfile_information"]
    offered = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
               for t in metadata["topics_with_message_count"]}
    assert [(p["reliability"], p["durability"]) for p in offered[ENGINE_CYCLE]] == [("reliable", "volatile")]
    assert offered[resolved(ACTUATION_TOPIC)] == [] and metadata["ros_distro"] == "jazzy"


def test_recorder_status_reads_back_and_names_the_topics_whose_publishers_it_does_not_all_hear():
    status = RecorderStatus({ENGINE_CYCLE_TOPIC: 1, DIAGNOSTICS_TOPIC: 3}, {ENGINE_CYCLE_TOPIC: 40, DIAGNOSTICS_TOPIC: 7})
    assert RecorderStatus.from_values({key: str(value) for key, value in status.values().items()}) == status
    assert status.unmatched({ENGINE_CYCLE_TOPIC: 2, DIAGNOSTICS_TOPIC: 3, REFERENCE_TOPIC: 1}) == {
        ENGINE_CYCLE_TOPIC: (1, 2)}
    assert status.unmatched({ENGINE_CYCLE_TOPIC: 1}) == {}


@pytest.mark.graph
def test_existing_bag_is_refused_and_left_untouched(tmp_path):
    with BagWriter(tmp_path / "bag") as writer:
        writer.add_topic(REFERENCE_TOPIC, MESSAGE_TYPES[REFERENCE_TOPIC])
    before = {p.name: p.read_bytes() for p in (tmp_path / "bag").iterdir()}
    with ros_run("h2df_bringup", "recorder_node", {"run_dir": str(tmp_path)}, tmp_path) as recorder:
        assert recorder.wait(30.0) == 2
    assert "exists and is not empty; a bag is never overwritten" in (tmp_path / "recorder_node.log").read_text()
    assert {p.name: p.read_bytes() for p in (tmp_path / "bag").iterdir()} == before


@pytest.mark.graph
@pytest.mark.parametrize("parameters, message", [
    ({"run_dir": ""}, "parameter run_dir is required"),
    ({"topics": ["/h2df/engine_cycle", "h2df/enigne_cycle"]}, "unknown h2df/enigne_cycle; known: h2df/engine_cycle"),
    ({"flush_period_s": 2.0}, r"flush_period_s=2.0 must be in \[0.01, 1.0\]"),
    ({"topics": []}, r"parameter topics is empty: give the topics to record, e.g. .*or leave it out"),
])
def test_bad_parameters_exit_2_with_what_to_do(parameters, message, tmp_path):
    with ros_run("h2df_bringup", "recorder_node", {"run_dir": str(tmp_path), **parameters}, tmp_path) as recorder:
        assert recorder.wait(30.0) == 2
    assert re.search(message, (tmp_path / "recorder_node.log").read_text())
    assert not (tmp_path / "bag").exists()


@pytest.mark.graph
@pytest.mark.parametrize("run_dir", ["run", "run/inside"], ids=["a file", "below a file"])
def test_a_run_dir_that_cannot_hold_a_bag_exits_2_and_leaves_the_file_untouched(run_dir, tmp_path):
    (tmp_path / "run").write_text("not a directory")
    with ros_run("h2df_bringup", "recorder_node", {"run_dir": str(tmp_path / run_dir)}, tmp_path) as recorder:
        assert recorder.wait(30.0) == 2
    log = (tmp_path / "recorder_node.log").read_text()
    assert re.search(r"cannot create the bag .*run.*/bag \(Not a directory\): give a run_dir that is a directory",
                     log) and "Traceback" not in log, log
    assert (tmp_path / "run").read_text() == "not a directory"


# The writer alone: what a SIGKILL leaves is what is on disk while the writer is open, so copying the open bag's
# directory gives that state exactly; cutting the copy's last bytes gives a kill inside a flush.

LoadReference = message_class(MESSAGE_TYPES[REFERENCE_TOPIC])
Header = message_class("std_msgs/msg/Header")
Time = message_class("builtin_interfaces/msg/Time")


def reference(cycle: int) -> LoadReference:
    return LoadReference(header=Header(stamp=Time(sec=0, nanosec=0), frame_id=""), cycle=cycle, origin=0,
                         imep_ref_bar=5.0 + cycle / 100)


@pytest.fixture
def open_bag(tmp_path):
    """A bag still being written (the test closes it): cycles 0-19 flushed in two flushes, 20-24 written after."""
    writer = BagWriter(tmp_path / "bag")
    writer.open()
    writer.add_topic(REFERENCE_TOPIC, MESSAGE_TYPES[REFERENCE_TOPIC])
    writer.add_topic(ENGINE_CYCLE_TOPIC, MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
    for first, last in ((0, 10), (10, 20)):
        for k in range(first, last):
            writer.write(REFERENCE_TOPIC, k * 80_000_000, reference(k))
        writer.flush()
    for k in range(20, 25):
        writer.write(REFERENCE_TOPIC, k * 80_000_000, reference(k))
    return writer


def reference_cycles(bag) -> list[int]:
    return [m.cycle for _, _, m in read_messages(bag, [REFERENCE_TOPIC])]


def test_flushed_messages_survive_a_kill_and_the_closed_bag_has_all(open_bag, tmp_path):
    shutil.copytree(tmp_path / "bag", tmp_path / "killed")
    assert reference_cycles(tmp_path / "killed") == list(range(20))
    assert [m.cycle for m in mcap_read(tmp_path / "killed", REFERENCE_TOPIC)[0]] == list(range(20))
    assert bag_message_counts(tmp_path / "killed") == {resolved(REFERENCE_TOPIC): 20, resolved(ENGINE_CYCLE_TOPIC): 0}
    open_bag.close()
    assert reference_cycles(tmp_path / "bag") == list(range(25))
    assert mcap_read(tmp_path / "bag", REFERENCE_TOPIC)[1]   # closed: indexed


@pytest.mark.parametrize("cut_bytes", [1, 30, 58, 120, 400])
def test_a_kill_inside_a_flush_is_recovered_up_to_the_flush_before(open_bag, tmp_path, cut_bytes):
    open_bag.flush()   # the last flush, cut short below as a kill inside it would
    shutil.copytree(tmp_path / "bag", tmp_path / "torn")
    open_bag.close()
    mcap_file = next((tmp_path / "torn").glob("*.mcap"))
    size = mcap_file.stat().st_size
    with open(mcap_file, "r+b") as stream:
        stream.truncate(size - cut_bytes)
    with pytest.raises(ValueError, match="recover_bag"):
        reference_cycles(tmp_path / "torn")
    assert recover_bag(tmp_path / "torn") > 0
    cycles = reference_cycles(tmp_path / "torn")
    assert cycles in (list(range(20)), list(range(25)))   # the torn flush's chunk is lost, or kept when it was whole
    assert [m.cycle for m in mcap_read(tmp_path / "torn", REFERENCE_TOPIC)[0]] == cycles
    assert recover_bag(tmp_path / "torn") == 0
