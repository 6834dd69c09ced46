"""A bag of h2df_msgs written by h2df_common.bag (rosbag2 layout, MCAP, metadata version 9) reads back equal
with rosbags and with the mcap library's ROS 2 decoder; a damaged one fails with one ValueError that names it."""

from __future__ import annotations

import math
import random
import re
import shutil
import struct

import numpy as np
import pytest
from h2df_common.bag import BagWriter, bag_custom_data, read_messages
from h2df_common.msgtypes import message_class, typestore
from h2df_common.yaml12 import read_yaml, read_yaml_file
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader

ENGINE_CYCLE = "h2df_msgs/msg/EngineCycle"
SELECTOR_STATUS = "h2df_msgs/msg/SelectorStatus"


def engine_cycle(k: int):
    Header = message_class("std_msgs/msg/Header")
    Time = message_class("builtin_interfaces/msg/Time")
    EngineCycle = message_class(ENGINE_CYCLE)
    return EngineCycle(
        header=Header(stamp=Time(sec=k, nanosec=80_000_000), frame_id="virtual_rig"),
        cycle=k, source=EngineCycle.SOURCE_MABX,
        imep_bar=6.0 + 0.01 * k, nox_ppm=600.0 + k, soot_mg_m3=0.3, mprr_bar_per_deg=4.5,
        doi_main_ms=0.35, p2m_us=1000.0, soi_main_deg=-2.0 + 0.1 * k, doi_h2_ms=3.0,
        engine_speed_rpm=1500.0, h2_energy_share_pct=55.0, ca50_deg=math.nan,
        load_request_valid=k % 2 == 0, load_request_imep_bar=7.0 if k % 2 == 0 else math.nan,
        status_flags=EngineCycle.STATUS_RL_ACTIVE, safety_stop_flags=0)


def selector_status(k: int):
    Header = message_class("std_msgs/msg/Header")
    Time = message_class("builtin_interfaces/msg/Time")
    return message_class(SELECTOR_STATUS)(
        header=Header(stamp=Time(sec=k, nanosec=0), frame_id=""), cycle=k + 1, answers_cycle=k, source=0,
        chosen="ppo", leader="ppo", reason="ppo passed", operating_state="steady",
        candidates=["ppo", "td3"], rejections=["", ""], offered=np.array([True, k % 2 == 0]),
        predicted_costs=np.array([-1.5 - 0.01 * k, math.nan if k % 2 else -2.0]), reference_imep_bar=6.0 + 0.01 * k,
        chosen_answers_cycle=k, chosen_doi_main_ms=0.36, chosen_p2m_us=1010.0, chosen_soi_main_deg=-2.5,
        chosen_doi_h2_ms=3.1,
        predicted_imep_bar=6.1, predicted_nox_ppm=610.0, predicted_soot_mg_m3=0.3, predicted_mprr_bar_per_deg=4.4,
        shield_flags=0, interventions=0, turnaround_us=250.0, loop_latency_us=900.0)


@pytest.fixture
def bag(tmp_path):
    path = tmp_path / "run_bag"
    with BagWriter(path, custom_data={"origin": "test"}) as writer:
        writer.add_topic("/h2df/engine_cycle", ENGINE_CYCLE)
        writer.add_topic("/h2df/selector_status", SELECTOR_STATUS)
        for k in range(100):
            writer.write("/h2df/engine_cycle", 1_000 + k * 80_000_000, engine_cycle(k))
            writer.write("/h2df/selector_status", 1_001 + k * 80_000_000, selector_status(k))
    return path


def fields_equal(a, b) -> bool:
    """Equal field by field, NaN equal to NaN, nested messages and lists compared recursively."""
    if hasattr(a, "__dataclass_fields__") or hasattr(a, "__slots__"):
        names = [n for n in dir(a) if not n.startswith("_") and not n.isupper() and not callable(getattr(a, n))]
        return all(fields_equal(getattr(a, n), getattr(b, n)) for n in names)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if isinstance(a, np.ndarray):
        return a.dtype == np.asarray(b).dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(fields_equal(x, y) for x, y in zip(a, b))
    return a == b


def test_bag_is_rosbag2_mcap_version_9(bag):
    metadata = read_yaml_file(bag / "metadata.yaml")["rosbag2_bagfile_information"]
    assert metadata["version"] == 9 and metadata["ros_distro"] == "jazzy"
    assert metadata["storage_identifier"] == "mcap"
    assert [f["path"] for f in metadata["files"]] == ["run_bag.mcap"]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in metadata["topics_with_message_count"]}
    assert counts == {"/h2df/engine_cycle": 100, "/h2df/selector_status": 100}
    assert bag_custom_data(bag) == {"origin": "test"}
    hashes = {t["topic_metadata"]["type_description_hash"] for t in metadata["topics_with_message_count"]}
    assert hashes == {typestore().hash_rihs01(ENGINE_CYCLE), typestore().hash_rihs01(SELECTOR_STATUS)}


RELIABLE_KEEP_LAST_50 = {
    "history": "keep_last", "depth": 50, "reliability": "reliable", "durability": "volatile",
    "deadline": {"sec": 9223372036, "nsec": 854775807}, "lifespan": {"sec": 9223372036, "nsec": 854775807},
    "liveliness": "automatic", "liveliness_lease_duration": {"sec": 9223372036, "nsec": 854775807},
    "avoid_ros_namespace_conventions": False}
"""An offered QoS profile as the ROS 2 recorder writes it (metadata version 9: policies by name)."""


def test_offered_qos_profiles_reach_metadata_mcap_channels_and_rosbags(tmp_path):
    path = tmp_path / "bag"
    with BagWriter(path) as writer:
        writer.add_topic("/h2df/engine_cycle", ENGINE_CYCLE)
        writer.add_topic("/h2df/selector_status", SELECTOR_STATUS)
        writer.offer_qos("/h2df/engine_cycle", [RELIABLE_KEEP_LAST_50])
        writer.write("/h2df/engine_cycle", 1, engine_cycle(0))
    metadata = read_yaml_file(path / "metadata.yaml")["rosbag2_bagfile_information"]
    offered = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
               for t in metadata["topics_with_message_count"]}
    assert offered == {"/h2df/engine_cycle": [RELIABLE_KEEP_LAST_50], "/h2df/selector_status": []}
    with open(path / "bag.mcap", "rb") as f:
        (channel,) = make_reader(f).get_summary().channels.values()
    assert read_yaml(channel.metadata["offered_qos_profiles"], "channel") == [RELIABLE_KEEP_LAST_50]
    reader = Reader(path)
    reader.open()
    try:
        (qos,) = next(c for c in reader.connections if c.topic == "/h2df/engine_cycle").ext.offered_qos_profiles
    finally:
        reader.close()
    assert (qos.history.name, qos.depth, qos.reliability.name, qos.durability.name) == (
        "KEEP_LAST", 50, "RELIABLE", "VOLATILE")


def test_qos_offered_after_a_topics_first_message_leaves_the_topic_readable(tmp_path):
    """A publisher of other QoS that joins later changes neither the channel nor metadata.yaml: where they differ,
    rosbags reads none of the topic's messages."""
    path = tmp_path / "bag"
    later = {**RELIABLE_KEEP_LAST_50, "depth": 10}
    with BagWriter(path) as writer:
        writer.add_topic("/h2df/engine_cycle", ENGINE_CYCLE)
        assert writer.offer_qos("/h2df/engine_cycle", [RELIABLE_KEEP_LAST_50])
        writer.write("/h2df/engine_cycle", 1, engine_cycle(0))
        assert not writer.offer_qos("/h2df/engine_cycle", [RELIABLE_KEEP_LAST_50, later])
        writer.write("/h2df/engine_cycle", 2, engine_cycle(1))
    metadata = read_yaml_file(path / "metadata.yaml")["rosbag2_bagfile_information"]
    (topic,) = metadata["topics_with_message_count"]
    assert topic["topic_metadata"]["offered_qos_profiles"] == [RELIABLE_KEEP_LAST_50]
    assert [message.cycle for _, _, message in read_messages(path)] == [0, 1]


def test_rosbags_reads_back_every_message_equal(bag):
    read = list(read_messages(bag))
    assert len(read) == 200
    cycles = [m for topic, _, m in read if topic == "/h2df/engine_cycle"]
    statuses = [m for topic, _, m in read if topic == "/h2df/selector_status"]
    assert all(fields_equal(m, engine_cycle(k)) for k, m in enumerate(cycles))
    assert all(fields_equal(m, selector_status(k)) for k, m in enumerate(statuses))
    assert not fields_equal(cycles[1], engine_cycle(2))  # the comparison can fail


def test_mcap_reader_decodes_the_same_messages(bag):
    with open(bag / "run_bag.mcap", "rb") as f:
        decoded = [(channel.topic, message.log_time, ros_msg)
                   for _, channel, message, ros_msg in make_reader(f, decoder_factories=[DecoderFactory()])
                   .iter_decoded_messages()]
    cycles = [m for topic, _, m in decoded if topic == "/h2df/engine_cycle"]
    assert len(cycles) == 100
    for k, m in enumerate(cycles):
        expected = engine_cycle(k)
        assert m.cycle == k
        assert m.imep_bar == expected.imep_bar and m.soi_main_deg == expected.soi_main_deg
        assert math.isnan(m.ca50_deg)
        assert m.load_request_valid == expected.load_request_valid
        assert m.header.frame_id == "virtual_rig"
    statuses = [m for topic, _, m in decoded if topic == "/h2df/selector_status"]
    assert list(statuses[0].candidates) == ["ppo", "td3"] and statuses[0].reason == "ppo passed"
    for k, status in enumerate(statuses[:2]):   # what a decision acted on decodes as written
        expected = selector_status(k)
        assert list(status.offered) == expected.offered.tolist()
        np.testing.assert_array_equal(status.predicted_costs, expected.predicted_costs)
        assert (status.reference_imep_bar, status.chosen_answers_cycle, status.chosen_doi_h2_ms) == (
            expected.reference_imep_bar, k, 3.1)


def test_writer_never_overwrites_a_bag(bag):
    with pytest.raises(Exception, match="exists already"):
        BagWriter(bag)


def test_topics_that_the_bag_does_not_have_read_nothing(bag):
    assert list(read_messages(bag, ["/h2df/actuation"])) == []


# -- damaged bags: the MCAP file's bytes changed after writing ---------------------------------------------------

DAMAGED = (r"(cannot be read|is damaged: reading stopped after \d+ messages).*h2df_common\.bag\.recover_bag.*"
           r"record it again or import it again with `h2df data import`")
"""What a damaged bag's error says: where reading stopped, and what to do for a cut file and for a corrupt one."""


def damaged_copy(bag, folder, damage):
    """A copy of ``bag`` in ``folder`` whose MCAP file's bytes ``damage`` changed in place."""
    copy = shutil.copytree(bag, folder / "damaged")
    mcap = next(copy.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    damage(data)
    mcap.write_bytes(data)
    return copy


def flipped_bits(seed: int):
    """1 to 3 bits flipped anywhere, drawn from ``seed``."""
    def damage(data: bytearray) -> None:
        rng = random.Random(seed)
        for bit in rng.sample(range(len(data) * 8), rng.randint(1, 3)):
            data[bit // 8] ^= 1 << bit % 8
    return damage


def test_a_bag_with_flipped_bits_reads_or_fails_with_a_value_error_naming_it(bag, tmp_path):
    """Each of 150 seeded copies reads (a flip in the summary's statistics or indexes can go unnoticed) or raises
    ValueError naming the bag and what to do; any other exception fails the test. A flip inside the chunk, where
    the messages are, is caught by the chunk's CRC."""
    refused = 0
    for seed in range(150):
        copy = damaged_copy(bag, tmp_path / str(seed), flipped_bits(seed))
        try:
            list(read_messages(copy))
        except ValueError as error:
            assert str(error).startswith(str(copy)) and re.search(DAMAGED, str(error)), error
            refused += 1
    assert refused >= 10   # the flips hit lengths, strings and the index, not only values


def header_length_huge(data: bytearray) -> None:
    """The length of the file's first record (the header) made 2^62: opening it asks for that many bytes."""
    struct.pack_into("<Q", data, 9, 2**62)


def chunk_size_huge(data: bytearray) -> None:
    """The compressed size in the summary's chunk index made 2^62: reading the chunk asks for that many bytes."""
    (at,) = struct.unpack_from("<Q", data, len(data) - 28)   # the footer's summary start
    while data[at] != 0x08:   # to the chunk index record: opcode (1 byte), length (8), body
        at += 9 + struct.unpack_from("<Q", data, at + 1)[0]
    at += 9 + 32   # message start and end time, chunk start offset, chunk length
    at += 4 + struct.unpack_from("<I", data, at)[0] + 8   # message index offsets, message index length
    at += 4 + struct.unpack_from("<I", data, at)[0]   # compression
    struct.pack_into("<Q", data, at, 2**62)


def frame_id_length_huge(data: bytearray) -> None:
    """The string length of engine cycle 10's header frame id made 2^24, inside the chunk."""
    at = -1
    for _ in range(11):
        at = data.index(b"virtual_rig\x00", at + 1)
    struct.pack_into("<I", data, at - 4, 1 << 24)


@pytest.mark.parametrize(("damage", "where"), [
    pytest.param(header_length_huge, r"cannot be read \(MemoryError\)", id="a record length beyond memory"),
    pytest.param(chunk_size_huge, r"reading stopped after 0 messages \(the last one reached: none; MemoryError\)",
                 id="a chunk size beyond memory"),
    pytest.param(frame_id_length_huge, r"reading stopped after 0 messages \(the last one reached: none; "
                 r"Chunk checksum mismatch", id="a string length changed inside the chunk"),
    pytest.param(lambda data: data.__delitem__(slice(len(data) // 2, None)), r"cannot be read \(File end magic",
                 id="cut in half"),
])
def test_a_damaged_bag_names_where_reading_stopped(damage, where, bag, tmp_path):
    copy = damaged_copy(bag, tmp_path, damage)
    with pytest.raises(ValueError, match=where) as refused:
        list(read_messages(copy))
    assert str(refused.value).startswith(str(copy)) and re.search(DAMAGED, str(refused.value))


def test_a_message_that_does_not_decode_names_where_reading_stopped(tmp_path):
    """A message whose bytes are not its type's CDR (written as a recorder writes what it receives): the messages
    before it are read, then one ValueError names it."""
    path = tmp_path / "bag"
    with BagWriter(path) as writer:
        writer.add_topic("/h2df/engine_cycle", ENGINE_CYCLE)
        for k in range(20):
            writer.write("/h2df/engine_cycle", k, engine_cycle(k))
        writer.write_raw("/h2df/engine_cycle", 20, b"\x00\x01\x00\x00\xff\xff\xff\x00")
    read = []
    with pytest.raises(ValueError, match=r"reading stopped after 20 messages \(the last one reached: "
                                         r"/h2df/engine_cycle at log time 20 ns; SerdeError") as refused:
        read.extend(read_messages(path))
    assert [m.cycle for _, _, m in read] == list(range(20))
    assert str(refused.value).startswith(str(path)) and re.search(DAMAGED, str(refused.value))
