"""The message types without a ROS runtime: rosbags' ROS 2 Jazzy typestore with every ``h2df_msgs`` type registered
from the ``.msg`` files that package installs, found through the ament index.

The cores take their messages' constants from here (``message_class("h2df_msgs/msg/EngineCycle").STATUS_RL_ACTIVE``:
one source of truth, the ``.msg`` file), :mod:`h2df_common.bag` its types, hashes and schemas. It is apart from
the bag's reading and writing so that a node that needs a constant does not import the bag libraries (mcap,
rosbags' reader): the agent node's imports 0.47 s with them, 0.38 s without (best of 5).
"""

from __future__ import annotations

import functools
import pathlib

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

MESSAGE_PACKAGE = "h2df_msgs"
ROS_DISTRO = "jazzy"
"""The ROS 2 distribution of the message definitions (the typestore's, :func:`typestore`), and of the bags'."""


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


def message_definition(msgtype: str) -> str:
    """The ``ros2msg`` schema text of ``msgtype`` with the definitions it uses, as MCAP files (and Foxglove) carry
    it."""
    return typestore().generate_msgdef(msgtype, ros_version=2)[0]
