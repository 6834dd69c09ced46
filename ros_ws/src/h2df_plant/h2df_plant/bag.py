"""Reading and writing rosbag2 MCAP bags of h2df messages with rosbags (no ROS runtime needed).

Bags are rosbag2 directories (``metadata.yaml`` + one ``.mcap`` file, CDR,
metadata version 9), readable by ``ros2 bag``, rosbags and the mcap tools.
The h2df message types are registered from the ``.msg`` files that the
``h2df_msgs`` package installs, found through the ament index.
"""

from __future__ import annotations

import functools
import pathlib
from collections.abc import Iterable, Iterator

import yaml
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

MESSAGE_PACKAGE = "h2df_msgs"
METADATA_VERSION = 9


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
        self._writer.open()
        return self

    def __exit__(self, *exc_info) -> None:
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


def read_messages(path: str | pathlib.Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
    """Yield ``(topic, timestamp_ns, message)`` of a bag in log-time order, optionally only ``topics``."""
    path = pathlib.Path(path)
    if not (path / "metadata.yaml").is_file():
        raise FileNotFoundError(f"{path} is not a rosbag2 bag (no metadata.yaml)")
    store = typestore()
    with Reader(path) as reader:
        wanted = set(topics) if topics is not None else None
        connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
        for connection, timestamp, raw in reader.messages(connections=connections):
            yield connection.topic, timestamp, store.deserialize_cdr(raw, connection.msgtype)


def bag_custom_data(path: str | pathlib.Path) -> dict[str, str]:
    """The ``custom_data`` of a bag's ``metadata.yaml`` (provenance such as the source file)."""
    metadata_file = pathlib.Path(path) / "metadata.yaml"
    if not metadata_file.is_file():
        raise FileNotFoundError(f"{path} is not a rosbag2 bag (no metadata.yaml)")
    metadata = yaml.safe_load(metadata_file.read_text())["rosbag2_bagfile_information"]
    return dict(metadata.get("custom_data") or {})
