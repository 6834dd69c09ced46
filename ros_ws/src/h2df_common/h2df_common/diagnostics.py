"""What a node reports on ``/diagnostics``, without rclpy: the levels, and one status as plain values.

A core describes its state as a :class:`Health`; the node sends it with
:class:`h2df_common.graph.DiagnosticsPublisher`, readers take it apart with :func:`values_of`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from h2df_common.msgtypes import message_class

_STATUS = message_class("diagnostic_msgs/msg/DiagnosticStatus")
OK, WARN, ERROR = _STATUS.OK, _STATUS.WARN, _STATUS.ERROR
"""The levels of ``diagnostic_msgs/DiagnosticStatus`` (from its ``.msg`` file), as integers."""


@dataclass(frozen=True)
class Health:
    """One status on ``/diagnostics``: a level, a line of text and flat values (floats sent with 6 digits)."""

    level: int
    message: str
    values: dict[str, object] = field(default_factory=dict)


def values_of(array) -> dict[str, str]:
    """The key-value pairs of the first status of a ``DiagnosticArray`` (rclpy's or rosbags'), as a dict."""
    return {pair.key: pair.value for pair in array.status[0].values}
