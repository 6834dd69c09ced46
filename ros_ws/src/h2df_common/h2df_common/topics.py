"""Topic names of the h2df graph, the message type each carries, where a run directory keeps them, and how a bag's
topics are found under a namespace (pure: no rclpy).

Nodes, the recorder, bag readers and reports take names from here. The names are relative (``h2df/engine_cycle``,
no leading slash), as ROS nodes should use them: each node resolves them in its namespace, so ``-r __ns:=/rig1``
or launch's ``namespace`` puts a whole graph under ``/rig1/h2df/...`` and ``/rig1/diagnostics``, and two rigs share
one DDS domain. A bag holds resolved names: the recorder's those of its namespace (``/rig1/h2df/engine_cycle``), a
bag written outside a graph (data import, validation) those of the root namespace (``/h2df/engine_cycle``).
Bag readers ask for the relative name and find the topic under whichever namespace it was recorded in
(:func:`find_recorded`).
"""

from __future__ import annotations

from collections.abc import Iterable

BAG_DIR = "bag"
"""The bag's directory inside a run directory (the recorder writes it, reports read it)."""

ENGINE_CYCLE_TOPIC = "h2df/engine_cycle"
ACTUATION_TOPIC = "h2df/actuation"
REFERENCE_TOPIC = "h2df/reference"
CANDIDATE_TOPIC = "h2df/candidates"
SELECTOR_STATUS_TOPIC = "h2df/selector_status"
DIAGNOSTICS_TOPIC = "diagnostics"

MESSAGE_TYPES = {
    ENGINE_CYCLE_TOPIC: "h2df_msgs/msg/EngineCycle",
    ACTUATION_TOPIC: "h2df_msgs/msg/Actuation",
    REFERENCE_TOPIC: "h2df_msgs/msg/LoadReference",
    CANDIDATE_TOPIC: "h2df_msgs/msg/PolicyAction",
    SELECTOR_STATUS_TOPIC: "h2df_msgs/msg/SelectorStatus",
    DIAGNOSTICS_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
}
"""Topic -> ROS message type name, as written into bags."""


def message_type(topic: str) -> str | None:
    """The message type of an h2df topic named relative (``h2df/engine_cycle``) or in the root namespace
    (``/h2df/engine_cycle``); ``None`` for any other name."""
    return MESSAGE_TYPES.get(topic.removeprefix("/"))


def topic_types(topics: Iterable[str]) -> dict[str, str]:
    """Topic -> message type of each of ``topics`` (:func:`message_type`), each once, in the given order;
    ``ValueError`` naming those that are not h2df topics."""
    if unknown := [topic for topic in topics if message_type(topic) is None]:
        raise ValueError(f"parameter topics: unknown {', '.join(unknown)}; known: {', '.join(MESSAGE_TYPES)}")
    return {topic: message_type(topic) for topic in topics}


def resolved(topic: str, namespace: str = "/") -> str:
    """``topic`` resolved in ``namespace`` as ROS resolves a relative name (an absolute one stays as it is)."""
    return topic if topic.startswith("/") else f"{namespace.rstrip('/')}/{topic}"


def find_recorded(recorded: Iterable[str], topic: str) -> str | None:
    """The name among ``recorded`` (a bag's topics) that is ``topic`` under some namespace, or ``None``.

    ``h2df/engine_cycle`` (or ``/h2df/engine_cycle``) finds ``/h2df/engine_cycle`` and ``/rig1/h2df/engine_cycle``;
    a full name such as ``/rig1/h2df/engine_cycle`` finds itself only. ``ValueError`` if the bag holds the topic
    under several namespaces.
    """
    relative = topic.lstrip("/")
    found = sorted(name for name in recorded if name == f"/{relative}" or name.endswith(f"/{relative}"))
    if len(found) > 1:
        raise ValueError(f"the bag holds {relative} under several namespaces ({', '.join(found)}); ask for one of "
                         "them by its full name")
    return found[0] if found else None
