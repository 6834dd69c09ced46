"""Reading and writing rosbag2 MCAP bags of h2df messages with rosbags (no ROS runtime needed).

Bags are rosbag2 directories (``metadata.yaml`` + one ``.mcap`` file, CDR,
metadata version 9), readable by ``ros2 bag``, rosbags and the mcap tools.
The h2df message types are registered from the ``.msg`` files that the
``h2df_msgs`` package installs, found through the ament index.

Crash safety (a recorder killed with SIGKILL keeps what it wrote up to its last
:meth:`BagWriter.flush`). rosbags' MCAP writer keeps messages in an in-memory
chunk until it holds 1 MiB, and writes the summary, the footer and
``metadata.yaml`` only when the bag is closed; a killed writer would leave a
file that neither rosbags nor the mcap library opens, and minutes of data in
memory. :meth:`BagWriter.flush`, called at least once a second by the
recorder, therefore

1. closes the pending chunk (the messages reach the file),
2. ends the file provisionally with a DataEnd record and a footer without a
   summary, which the next chunk overwrites (the final close writes the
   indexed summary in its place),
3. hands the bytes to the operating system (no fsync: a killed process loses
   nothing the kernel has; a power cut may), and
4. rewrites ``metadata.yaml`` (atomically, by rename) with the counts so far.

After a SIGKILL the bag is thus a complete, summary-less MCAP file that
rosbags and the mcap library read by scanning (every message up to the last
flush), with a ``metadata.yaml`` that lists every topic. Only a kill that lands
inside a flush's few writes (microseconds), or, above 1 MiB of messages per
flush period, after rosbags wrote a full chunk of its own, leaves a file
without its end; :func:`recover_bag` cuts a torn last record off and ends the
file as a flush does, and :func:`read_messages` names it when it meets such a
bag. The flush uses rosbags' MCAP writer's ``chunk``, ``close_chunk`` and
``bio`` (rosbags is pinned in ``requirements/base.txt``; the recorder's tests
fail if they change).
"""

from __future__ import annotations

import functools
import os
import pathlib
import struct
from collections.abc import Iterable, Iterator

import yaml
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import DataEnd, Footer
from mcap.writer import MCAP0_MAGIC
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

MESSAGE_PACKAGE = "h2df_msgs"
METADATA_VERSION = 9


def _open_end() -> bytes:
    """The bytes of :data:`OPEN_END`, from the mcap library's records."""
    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return builder.end() + MCAP0_MAGIC


OPEN_END = _open_end()
"""What ends an MCAP file that is still being written: DataEnd, a footer with no summary, the closing magic."""


def message_definitions_dir() -> pathlib.Path:
    """The ``msg/`` folder of the installed ``h2df_msgs`` package.

    Raises ``FileNotFoundError`` that says to build and source the workspace
    when the package is not on ``AMENT_PREFIX_PATH``.
    """
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    try:
        return pathlib.Path(get_package_share_directory(MESSAGE_PACKAGE)) / "msg"
    except (PackageNotFoundError, KeyError, ValueError):
        raise FileNotFoundError(
            f"the {MESSAGE_PACKAGE} package is not installed on AMENT_PREFIX_PATH; "
            "run `make setup` and `source env.sh`") from None


@functools.cache
def typestore() -> Typestore:
    """A ROS 2 Jazzy typestore with every ``h2df_msgs`` type registered."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for msg_file in sorted(message_definitions_dir().glob("*.msg")):
        types.update(get_types_from_msg(msg_file.read_text(), f"{MESSAGE_PACKAGE}/msg/{msg_file.stem}"))
    store.register(types)
    return store


def message_class(msgtype: str):
    """The rosbags dataclass of ``msgtype``, e.g. ``"h2df_msgs/msg/EngineCycle"``."""
    return typestore().types[msgtype]


class BagWriter:
    """Writes messages (rosbags dataclasses or CDR bytes) into a new rosbag2 MCAP bag.

    Use as a context manager. ``custom_data`` lands in ``metadata.yaml``
    (``custom_data``), for provenance such as the source file and the applied
    alignment. The bag path must not exist: nothing is ever overwritten.
    """

    def __init__(self, path: str | pathlib.Path, custom_data: dict[str, str] | None = None) -> None:
        self._writer = Writer(pathlib.Path(path), version=METADATA_VERSION, storage_plugin=StoragePlugin.MCAP)
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(key, value)
        self._connections: dict[str, object] = {}

    def __enter__(self) -> BagWriter:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def open(self) -> None:
        """Create the bag directory and its MCAP file (what entering the ``with`` block does)."""
        self._writer.open()

    def close(self) -> None:
        """Write the indexed summary and the final ``metadata.yaml`` (what leaving the ``with`` block does)."""
        self._writer.close()

    def set_custom_data(self, key: str, value: str) -> None:
        """Add ``key: value`` to the bag's ``custom_data`` (written when the bag is closed)."""
        self._writer.set_custom_data(key, value)

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare ``topic`` with its type; writing to an undeclared topic raises ``KeyError``."""
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=typestore())

    def write(self, topic: str, timestamp_ns: int, message: object) -> None:
        """Serialise ``message`` (a rosbags dataclass of the topic's type) and write it."""
        connection = self._connections[topic]
        self._writer.write(connection, timestamp_ns, typestore().serialize_cdr(message, connection.msgtype))

    def write_raw(self, topic: str, timestamp_ns: int, cdr: bytes) -> None:
        """Write an already CDR-serialised message (as a ROS subscription delivers it with ``raw=True``)."""
        self._writer.write(self._connections[topic], timestamp_ns, cdr)

    def flush(self) -> None:
        """Make every message written so far readable from the files, even if this process is killed next.

        Closes rosbags' pending chunk, ends the MCAP file provisionally (see
        the module docstring), hands it to the operating system and rewrites
        ``metadata.yaml`` with every declared topic and the counts so far.
        """
        storage = self._writer.storage
        if storage.chunk.msgs:
            storage.close_chunk()
        data_end = storage.bio.tell()
        storage.bio.write(OPEN_END)
        storage.bio.flush()
        storage.bio.seek(data_end)   # the next chunk, or the final summary, overwrites the provisional end
        self._write_metadata()

    def _write_metadata(self) -> None:
        """``metadata.yaml`` as rosbags writes it when closing, for the messages written so far."""
        writer = self._writer
        count = sum(writer.counts.values())
        mcap_name = writer.storage.path.name
        span = {"duration": {"nanoseconds": max(0, writer.max_timestamp - writer.min_timestamp)},
                "starting_time": {"nanoseconds_since_epoch": writer.min_timestamp}}
        topics = [{"topic_metadata": {"name": c.topic, "type": c.msgtype, "serialization_format": "cdr",
                                      "offered_qos_profiles": [], "type_description_hash": c.digest},
                   "message_count": writer.counts[c.id]} for c in writer.connections]
        metadata = {"rosbag2_bagfile_information": {
            "version": writer.version, "storage_identifier": "mcap", "relative_file_paths": [mcap_name], **span,
            "message_count": count, "topics_with_message_count": topics, "compression_format": "",
            "compression_mode": "", "files": [{"path": mcap_name, **span, "message_count": count}],
            "custom_data": writer.custom_data or None, "ros_distro": "rosbags"}}
        partial = writer.metapath.with_suffix(".yaml.tmp")
        partial.write_text(yaml.dump(metadata, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper)))   # libyaml: fast
        os.replace(partial, writer.metapath)


WHAT_TO_DO = ("if its recorder was killed while writing, h2df_plant.bag.recover_bag (or `h2df report`) cuts off "
              "the torn record; if the file is corrupt, record it again or import it again with `h2df data import`")
"""What a damaged bag's error says to do."""


def _open_reader(path: pathlib.Path) -> Reader:
    """``path`` opened with rosbags; ``FileNotFoundError`` if it is no bag, ``ValueError`` if it is damaged."""
    if not (path / "metadata.yaml").is_file():
        raise FileNotFoundError(f"{path} is not a rosbag2 bag (no metadata.yaml)")
    reader = Reader(path)
    try:
        reader.open()
    except Exception as error:   # rosbags parses the file unchecked: a damaged one fails in any way (MemoryError too)
        raise ValueError(f"{path} cannot be read ({_reason(error)}); {WHAT_TO_DO}") from None
    return reader


def _reason(error: Exception) -> str:
    """What went wrong, in words: rosbags' own message, else the exception's type and message (MemoryError has none)."""
    return str(error) if isinstance(error, ReaderError) else f"{type(error).__name__}: {error}".removesuffix(": ")


def bag_topic_types(path: str | pathlib.Path) -> dict[str, str]:
    """Topic -> message type of the bag at ``path``, as its MCAP file declares them.

    ``FileNotFoundError`` if ``path`` is no bag, ``ValueError`` naming it and
    what to do if it cannot be read.
    """
    reader = _open_reader(pathlib.Path(path))
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


def read_messages(path: str | pathlib.Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
    """Yield ``(topic, timestamp_ns, message)`` of a bag in log-time order, optionally only ``topics``.

    ``FileNotFoundError`` if ``path`` is no bag; ``ValueError`` naming the bag,
    where reading stopped and what to do if it is damaged (cut short, bits
    flipped), whether that shows when it is opened or only on the way through.
    """
    path = pathlib.Path(path)
    store = typestore()
    reader = _open_reader(path)
    read, last = 0, "none"
    try:
        wanted = set(topics) if topics is not None else None
        connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
        if not connections:   # rosbags reads every topic when given none
            return
        for connection, timestamp, raw in reader.messages(connections=connections):
            last = f"{connection.topic} at log time {timestamp} ns"
            message = store.deserialize_cdr(raw, connection.msgtype)
            yield connection.topic, timestamp, message   # what the caller does with it is not caught below
            read += 1
    except Exception as error:   # as in _open_reader: any error from the file's bytes means a damaged file
        raise ValueError(f"{path} is damaged: reading stopped after {read} messages (the last one reached: {last}; "
                         f"{_reason(error)}); {WHAT_TO_DO}") from None
    finally:
        reader.close()


def _bag_metadata(path: str | pathlib.Path) -> dict:
    """The ``rosbag2_bagfile_information`` of a bag's ``metadata.yaml``."""
    metadata_file = pathlib.Path(path) / "metadata.yaml"
    if not metadata_file.is_file():
        raise FileNotFoundError(f"{path} is not a rosbag2 bag (no metadata.yaml)")
    return yaml.safe_load(metadata_file.read_text())["rosbag2_bagfile_information"]


def bag_custom_data(path: str | pathlib.Path) -> dict[str, str]:
    """The ``custom_data`` of a bag's ``metadata.yaml`` (provenance such as the source file)."""
    return dict(_bag_metadata(path).get("custom_data") or {})


def bag_message_counts(path: str | pathlib.Path) -> dict[str, int]:
    """Topic -> messages, as the bag's ``metadata.yaml`` says (for a bag being written: at its last flush)."""
    return {t["topic_metadata"]["name"]: t["message_count"] for t in _bag_metadata(path)["topics_with_message_count"]}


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
