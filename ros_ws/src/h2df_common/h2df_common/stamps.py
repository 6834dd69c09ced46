"""Time stamps: absolute nanoseconds to and from ``builtin_interfaces/Time``, for rclpy and rosbags messages alike."""

from __future__ import annotations

NS_PER_S = 1_000_000_000


def stamp_from_ns(nanoseconds: int, time_class: type | None = None):
    """The ``builtin_interfaces/Time`` of ``nanoseconds``: an instance of ``time_class``, by default the rosbags
    class (for bags); a node passes rclpy's ``builtin_interfaces.msg.Time``."""
    if time_class is None:
        from h2df_common.msgtypes import message_class

        time_class = message_class("builtin_interfaces/msg/Time")
    sec, nanosec = divmod(int(nanoseconds), NS_PER_S)
    return time_class(sec=sec, nanosec=nanosec)


def ns_from_stamp(stamp) -> int:
    """The nanoseconds of a ``builtin_interfaces/Time`` (rclpy's or rosbags')."""
    return stamp.sec * NS_PER_S + stamp.nanosec
