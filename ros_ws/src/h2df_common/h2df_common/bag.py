"""Reading and writing rosbag2 MCAP bags of h2df messages (no ROS runtime needed).

Bags are rosbag2 directories (``metadata.yaml`` + one ``.mcap`` file, CDR,
metadata version 9, profile ``ros2``), readable by ``ros2 bag``, rosbags and
the mcap tools. They are written with the ``mcap`` library's writer and read
with rosbags; the h2df message types are registered from the ``.msg`` files
that the ``h2df_msgs`` package installs (:mod:`h2df_common.msgtypes`).
``metadata.yaml`` carries, as the ROS 2 recorder writes it, each topic's
type, type hash and offered QoS profiles, and ``ros_distro: jazzy`` (the
distribution whose message definitions the bags use).

Crash safety (a recorder killed with SIGKILL keeps what it wrote up to its last
:meth:`BagWriter.flush`). The MCAP writer keeps messages in an in-memory
chunk, and the summary, the footer and ``metadata.yaml`` come only when the bag
is closed; a killed writer would leave a file that neither rosbags nor the mcap
library opens. :meth:`BagWriter.flush`, called at least once a second by the
recorder, therefore

1. ends the pending chunk and hands the file's bytes to the operating system
   (the mcap writer's ``flush``; no fsync: a killed process loses nothing the
   kernel has, a power cut may),
2. ends the file provisionally with a DataEnd record and a footer without a
   summary (:data:`OPEN_END`), which the next chunk overwrites (the final close
   writes the indexed summary in its place), and
3. rewrites ``metadata.yaml`` (atomically, by rename) with the counts so far.

After a SIGKILL the bag is thus a complete, summary-less MCAP file that
rosbags and the mcap library read by scanning (every message up to the last
flush), with a ``metadata.yaml`` that lists every topic. Only a kill that lands
inside a flush's few writes, or after the writer ended a full chunk (1 MiB) of
its own between flushes, leaves a file without its end; :func:`recover_bag`
cuts a torn last record off and ends the file as a flush does, and
:func:`read_messages` names it when it meets such a bag.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import struct
from collections.abc import Iterable, Iterator, Sequence
from importlib.metadata import version

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import DataEnd, Footer
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer
from rosbags.rosbag2 import Reader, ReaderError

from h2df_common.msgtypes import ROS_DISTRO, message_definition, typestore
from h2df_common.topics import find_recorded, resolved
from h2df_common.yaml12 import read_yaml_file

METADATA_VERSION = 9
METADATA_FILE = "metadata.yaml"


def _open_end() -> bytes:
    """The bytes of :data:`OPEN_END`, from the mcap library's records."""
    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return builder.end() + MCAP0_MAGIC


OPEN_END = _open_end()
"""What ends an MCAP file that is still being written: DataEnd, a footer with no summary, the closing magic."""


@dataclasses.dataclass
class _Topic:
    """One declared topic of a bag being written."""

    msgtype: str
    type_hash: str
    """Its type's RIHS01 hash, as rosidl computes it."""
    offered_qos_profiles: list[dict]
    count: int = 0
    channel: int | None = None
    """The MCAP channel's id, once its first message was written."""


class BagWriter:
    """Writes messages (rosbags dataclasses or CDR bytes) into a new rosbag2 MCAP bag.

    Use as a context manager. ``custom_data`` lands in ``metadata.yaml``
    (``custom_data``), for provenance such as the source file and the applied
    alignment. The bag path must not exist: nothing is ever overwritten.
    """

    def __init__(self, path: str | pathlib.Path, custom_data: dict[str, str] | None = None) -> None:
        self.path = pathlib.Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already; a bag is never overwritten")
        self._custom_data = dict(custom_data or {})
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._time_range = (2**63 - 1, 0)
        self._file = None
        self._mcap: Writer | None = None

    @property
    def _mcap_name(self) -> str:
        return f"{self.path.name}.mcap"

    def __enter__(self) -> BagWriter:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def open(self) -> None:
        """Create the bag directory and its MCAP file (what entering the ``with`` block does)."""
        self.path.mkdir(parents=True)
        self._file = (self.path / self._mcap_name).open("xb")
        self._mcap = Writer(self._file, compression=CompressionType.NONE)
        self._mcap.start(profile="ros2", library=f"h2df (mcap {version('mcap')})")

    def close(self) -> None:
        """Write the indexed summary and the final ``metadata.yaml`` (what leaving the ``with`` block does)."""
        metadata = self._metadata()
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": json.dumps(metadata, indent=2)})
        self._mcap.finish()
        self._file.truncate()   # a provisional end longer than the summary would stay behind it
        self._file.close()
        self._write_metadata(metadata)

    @property
    def counts(self) -> dict[str, int]:
        """Declared topic (resolved name) -> messages written to it so far."""
        return {topic: declared.count for topic, declared in self._topics.items()}

    def set_custom_data(self, key: str, value: str) -> None:
        """Add ``key: value`` to the bag's ``custom_data`` (in ``metadata.yaml`` from the next flush on)."""
        self._custom_data[key] = value

    def add_topic(self, topic: str, msgtype: str, offered_qos_profiles: Sequence[dict] = ()) -> None:
        """Declare ``topic`` with its type and the QoS profiles its publishers offer (rosbag2's keys: ``history``,
        ``depth``, ``reliability``, ...); writing to an undeclared topic raises ``KeyError``. A relative name is
        resolved in the root namespace (``h2df/engine_cycle`` is written as ``/h2df/engine_cycle``); every method
        takes either."""
        if resolved(topic) not in self._topics:
            self._topics[resolved(topic)] = _Topic(msgtype, typestore().hash_rihs01(msgtype),
                                                   list(offered_qos_profiles))

    def offer_qos(self, topic: str, offered_qos_profiles: Sequence[dict]) -> bool:
        """The QoS profiles that ``topic``'s publishers offer now, taken while its first message is still to come
        (into its MCAP channel, and into ``metadata.yaml`` from the next flush on); whether they were taken.

        Once the first message is written its channel's profiles are fixed, and ``metadata.yaml`` keeps them: where
        the two differ, rosbags reads none of the topic's messages. The ROS 2 recorder, too, writes the profiles of
        the publishers it knew when it subscribed."""
        declared = self._topics[resolved(topic)]
        if declared.channel is not None:
            return False
        declared.offered_qos_profiles = list(offered_qos_profiles)
        return True

    def write(self, topic: str, timestamp_ns: int, message: object) -> None:
        """Serialise ``message`` (a rosbags dataclass of the topic's type) and write it."""
        self.write_raw(topic, timestamp_ns, typestore().serialize_cdr(message, self._topics[resolved(topic)].msgtype))

    def write_raw(self, topic: str, timestamp_ns: int, cdr: bytes) -> None:
        """Write an already CDR-serialised message (as a ROS subscription delivers it with ``raw=True``)."""
        topic = resolved(topic)
        declared = self._topics[topic]
        if declared.channel is None:
            declared.channel = self._register_channel(topic, declared)
        self._mcap.add_message(declared.channel, log_time=timestamp_ns, data=cdr, publish_time=timestamp_ns)
        declared.count += 1
        self._time_range = (min(self._time_range[0], timestamp_ns), max(self._time_range[1], timestamp_ns))

    def _register_channel(self, topic: str, declared: _Topic) -> int:
        """The MCAP channel of ``topic`` (and its type's schema, once per type), as rosbag2 writes them."""
        if declared.msgtype not in self._schemas:
            self._schemas[declared.msgtype] = self._mcap.register_schema(
                declared.msgtype, "ros2msg", message_definition(declared.msgtype).encode())
        return self._mcap.register_channel(topic, "cdr", self._schemas[declared.msgtype], {
            "offered_qos_profiles": json.dumps(declared.offered_qos_profiles),
            "topic_type_hash": declared.type_hash})

    def flush(self) -> None:
        """Make every message written so far readable from the files, even if this process is killed next.

        Ends the pending chunk, ends the MCAP file provisionally (see the
        module docstring), hands it to the operating system and rewrites
        ``metadata.yaml`` with every declared topic and the counts so far.
        """
        self._mcap.flush()
        data_end = self._file.tell()
        self._file.write(OPEN_END)
        self._file.flush()
        self._file.seek(data_end)   # the next chunk, or the final summary, overwrites the provisional end
        self._write_metadata(self._metadata())

    def _metadata(self) -> dict:
        """The ``metadata.yaml`` content of the messages written so far, as the ROS 2 recorder writes it."""
        count = sum(declared.count for declared in self._topics.values())
        start, end = self._time_range if count else (0, 0)
        span = {"duration": {"nanoseconds": end - start}, "starting_time": {"nanoseconds_since_epoch": start}}
        topics = [{"topic_metadata": {"name": topic, "type": declared.msgtype, "serialization_format": "cdr",
                                      "offered_qos_profiles": declared.offered_qos_profiles,
                                      "type_description_hash": declared.type_hash},
                   "message_count": declared.count} for topic, declared in self._topics.items()]
        return {"rosbag2_bagfile_information": {
            "version": METADATA_VERSION, "storage_identifier": "mcap", "relative_file_paths": [self._mcap_name],
            **span, "message_count": count, "topics_with_message_count": topics, "compression_format": "",
            "compression_mode": "", "files": [{"path": self._mcap_name, **span, "message_count": count}],
            "custom_data": self._custom_data or None, "ros_distro": ROS_DISTRO}}

    def _write_metadata(self, metadata: dict) -> None:
        """``metadata.yaml``, atomically (by rename), as JSON: YAML 1.2 that is quick to write at every flush."""
        partial = self.path / f"{METADATA_FILE}.tmp"
        partial.write_text(json.dumps(metadata, indent=2) + "\n")
        os.replace(partial, self.path / METADATA_FILE)


WHAT_TO_DO = ("if its recorder was killed while writing, h2df_common.bag.recover_bag (or `h2df report`) cuts off "
              "the torn record; if the file is corrupt, record it again or import it again with `h2df data import`")
"""What a damaged bag's error says to do."""


def _open_reader(path: pathlib.Path) -> Reader:
    """``path`` opened with rosbags; ``FileNotFoundError`` if it is no bag, ``ValueError`` if it is damaged."""
    if not (path / METADATA_FILE).is_file():
        raise FileNotFoundError(f"{path} is not a rosbag2 bag (no {METADATA_FILE})")
    reader = Reader(path)
    try:
        reader.open()
    except Exception as error:   # rosbags parses the file unchecked: a damaged one fails in any way (MemoryError too)
        raise ValueError(f"{path} cannot be read ({_reason(error)}); {WHAT_TO_DO}") from None
    return reader


def _reason(error: Exception) -> str:
    """What went wrong, in words: rosbags' own message, else the exception's type and message (MemoryError has none)."""
    return str(error) if isinstance(error, ReaderError) else f"{type(error).__name__}: {error}".removesuffix(": ")


def by_asked_name(recorded: Iterable[str], topics: Iterable[str] | None) -> dict[str, str]:
    """Recorded name -> the name it was asked for (each of ``topics`` found under any namespace,
    :func:`h2df_common.topics.find_recorded`; a topic the bag lacks is left out); every name as itself when
    ``topics`` is ``None``."""
    recorded = list(recorded)
    if topics is None:
        return {name: name for name in recorded}
    return {found: topic for topic in topics if (found := find_recorded(recorded, topic)) is not None}


def bag_topic_types(path: str | pathlib.Path, topics: Iterable[str] | None = None) -> dict[str, str]:
    """Topic -> message type of the bag at ``path``, as its MCAP file declares them; with ``topics``, those of them
    it holds under the names asked for (:func:`by_asked_name`).

    ``FileNotFoundError`` if ``path`` is no bag, ``ValueError`` naming it and
    what to do if it cannot be read.
    """
    reader = _open_reader(pathlib.Path(path))
    try:
        asked = by_asked_name((c.topic for c in reader.connections), topics)
        return {asked[c.topic]: c.msgtype for c in reader.connections if c.topic in asked}
    finally:
        reader.close()


def read_messages(path: str | pathlib.Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
    """Yield ``(topic, timestamp_ns, message)`` of a bag in log-time order, optionally only ``topics``, each found
    under whichever namespace it was recorded in and yielded under the name asked for (:func:`by_asked_name`).

    ``FileNotFoundError`` if ``path`` is no bag; ``ValueError`` naming the bag,
    where reading stopped and what to do if it is damaged (cut short, bits
    flipped), whether that shows when it is opened or only on the way through.
    """
    path = pathlib.Path(path)
    store = typestore()
    reader = _open_reader(path)
    read, last = 0, "none"
    try:
        asked = by_asked_name((c.topic for c in reader.connections), topics)
        connections = [c for c in reader.connections if c.topic in asked]
        if not connections:   # rosbags reads every topic when given none
            return
        for connection, timestamp, raw in reader.messages(connections=connections):
            last = f"{connection.topic} at log time {timestamp} ns"
            message = store.deserialize_cdr(raw, connection.msgtype)
            yield asked[connection.topic], timestamp, message   # what the caller does with it is not caught below
            read += 1
    except Exception as error:   # as in _open_reader: any error from the file's bytes means a damaged file
        raise ValueError(f"{path} is damaged: reading stopped after {read} messages (the last one reached: {last}; "
                         f"{_reason(error)}); {WHAT_TO_DO}") from None
    finally:
        reader.close()


def _bag_metadata(path: str | pathlib.Path) -> dict:
    """The ``rosbag2_bagfile_information`` of a bag's ``metadata.yaml``."""
    metadata_file = pathlib.Path(path) / METADATA_FILE
    if not metadata_file.is_file():
        raise FileNotFoundError(f"{path} is not a rosbag2 bag (no {METADATA_FILE})")
    return read_yaml_file(metadata_file)["rosbag2_bagfile_information"]


def bag_custom_data(path: str | pathlib.Path) -> dict[str, str]:
    """The ``custom_data`` of a bag's ``metadata.yaml`` (provenance such as the source file)."""
    return dict(_bag_metadata(path).get("custom_data") or {})


def bag_message_counts(path: str | pathlib.Path, topics: Iterable[str] | None = None) -> dict[str, int]:
    """Topic -> messages, as the bag's ``metadata.yaml`` says (for a bag being written: at its last flush); with
    ``topics``, those of them it holds under the names asked for (:func:`by_asked_name`)."""
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in _bag_metadata(path)["topics_with_message_count"]}
    return {asked: counts[name] for name, asked in by_asked_name(counts, topics).items()}


def recover_bag(path: str | pathlib.Path) -> int:
    """Make a bag whose writer was killed inside a flush readable again; return the bytes cut off (0: it was).

    A bag whose MCAP file ends with the closing magic (closed, or ended by
    :meth:`BagWriter.flush`) is left as it is. Otherwise the file is cut after
    the last complete record of its data section (the torn one and anything
    after it go) and ended as a flush ends it; ``metadata.yaml`` already lists
    every topic.
    """
    mcap_file = pathlib.Path(path) / _bag_metadata(path)["relative_file_paths"][0]
    size = mcap_file.stat().st_size
    with mcap_file.open("r+b") as stream:
        stream.seek(max(0, size - len(MCAP0_MAGIC)))
        if stream.read() == MCAP0_MAGIC:
            return 0
        end = len(MCAP0_MAGIC)   # records follow the opening magic: opcode (1 byte), length (8), body
        while end + 9 <= size:
            stream.seek(end)
            opcode, length = struct.unpack("<BQ", stream.read(9))
            if opcode in (Opcode.DATA_END, Opcode.FOOTER) or end + 9 + length > size:
                break
            end += 9 + length
        stream.truncate(end)
        stream.seek(end)
        stream.write(OPEN_END)
    return size - end
