"""The recorder node: every ``/h2df`` topic and ``/diagnostics`` into ``<run_dir>/bag/``, a rosbag2 MCAP bag.

``ros2 run h2df_bringup recorder_node --ros-args -p run_dir:=runs/<id>`` with parameters:

- ``run_dir``: the run directory; the bag goes to ``<run_dir>/bag/``. An
  existing ``bag/`` that is not empty is refused (exit status 2): a bag is
  never overwritten.
- ``topics``: the topics to record, at least one, each one of
  ``h2df_common.topics.MESSAGE_TYPES`` (default: all of them), relative names
  resolved in the node's namespace (``-r __ns:=/rig1`` records
  ``/rig1/h2df/engine_cycle``); the bag and the status name them resolved.
- ``flush_period_s``: how often what was received is made safe in the files
  (0.01 to 1 s, default 0.5 s).

Messages are written as the subscriptions deliver them, serialised CDR
(``raw=True``, never deserialised), with the time of receipt (ROS clock, never
decreasing) as log time. Every topic is subscribed with :data:`RECORDER_QOS`.
Each topic's ``offered_qos_profiles`` in the bag are those its publishers in
the graph offer (one per publisher), as the ROS 2 recorder writes them.

The recorder tells the graph what it hears and what it made safe: a
:class:`h2df_common.recorder_status.RecorderStatus` on ``/diagnostics`` within
:data:`MATCH_CHECK_S` of one of its subscriptions matching or losing a
publisher, and after every flush. It counts its subscriptions' publishers on a
timer rather than through rclpy's ``matched`` event: each event handler is a
waitable its executor would rebuild into the wait set at every wake-up, seven
of them 60 µs of a recorder's 190 µs wait (docs/graph.md, The executor's wait).

Stopping: on SIGINT or SIGTERM (once or more often, ``ros2 launch``'s shutdown
included) it stops after the callback that runs, takes what is still on its
way to it (``h2df_common.graph.run_node``'s drain), closes the bag (indexed
summary and final ``metadata.yaml``) and exits with status 0. Crash safety: every
``flush_period_s`` the bag is flushed as :mod:`h2df_common.bag` describes, so a
recorder killed with SIGKILL leaves a bag that rosbags and the mcap library
open, holding everything received up to the last flush (at most
``flush_period_s`` lost). In the rare case that the kill tore the last write,
``h2df_common.bag.recover_bag`` (run by ``h2df report``) cuts the torn record off.
"""

from __future__ import annotations

import importlib
import json
import pathlib

import rclpy.logging
from h2df_common.bag import BagWriter
from h2df_common.diagnostics import OK, Health
from h2df_common.graph import (CYCLE_QOS, DiagnosticsPublisher, check_parameters, create_subscription,
                               declare_parameter, run_node)
from h2df_common.recorder_status import DIAGNOSTIC_NAME, RecorderStatus
from h2df_common.topics import BAG_DIR, MESSAGE_TYPES, topic_types
from rclpy.node import Node
from rclpy.qos import QoSProfile

MAX_FLUSH_PERIOD_S = 1.0
"""The longest allowed flush period: a killed recorder loses at most this much."""
MIN_FLUSH_PERIOD_S = 0.01
"""The shortest allowed flush period (each flush ends the file and rewrites metadata.yaml)."""
MATCH_CHECK_S = 0.1
"""How often the recorder counts the publishers its subscriptions matched."""
RECORDER_QOS = QoSProfile(depth=1000, reliability=CYCLE_QOS.reliability, history=CYCLE_QOS.history)
"""``CYCLE_QOS`` (reliable, keep last) with a queue of 1,000 messages instead of 50, so that a burst of messages or
a pause of this process (a flush, a busy machine) loses none (docs/graph.md, The recorder). The depth does not
enter QoS matching: every publisher of the graph still matches."""


def offered_qos(profile: QoSProfile) -> dict:
    """A publisher's QoS profile as rosbag2 writes it into ``offered_qos_profiles`` (metadata version 9)."""
    def duration(value) -> dict[str, int]:
        sec, nsec = divmod(value.nanoseconds, 1_000_000_000)
        return {"sec": sec, "nsec": nsec}
    return {"history": profile.history.name.lower(), "depth": profile.depth,
            "reliability": profile.reliability.name.lower(), "durability": profile.durability.name.lower(),
            "deadline": duration(profile.deadline), "lifespan": duration(profile.lifespan),
            "liveliness": profile.liveliness.name.lower(),
            "liveliness_lease_duration": duration(profile.liveliness_lease_duration),
            "avoid_ros_namespace_conventions": profile.avoid_ros_namespace_conventions}


def ros_message_type(name: str) -> type:
    """The generated Python class of a ROS message type name, e.g. ``"h2df_msgs/msg/EngineCycle"``."""
    package, _, type_name = name.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), type_name)


class RecorderNode(Node):
    """Subscribes to the configured topics and writes each message, as received, into the run's bag."""

    def __init__(self) -> None:
        super().__init__("recorder")
        run_dir = declare_parameter(self, "run_dir", "", "run directory; the bag goes to <run_dir>/bag/ (must not "
                                                         "hold a bag)")
        topics = declare_parameter(self, "topics", list(MESSAGE_TYPES), "topics to record, relative names (default: "
                                                                        "every h2df topic and diagnostics)")
        flush_period_s = declare_parameter(self, "flush_period_s", 0.5, "seconds between flushes to disk",
                                           bounds=(MIN_FLUSH_PERIOD_S, MAX_FLUSH_PERIOD_S))
        check_parameters(self)   # a typo stops it before the bag is made

        if not run_dir:
            raise ValueError("parameter run_dir is required: -p run_dir:=<directory> (the bag goes to <run_dir>/bag/)")
        if not topics:
            raise ValueError("parameter topics is empty: give the topics to record, e.g. -p "
                             f"\"topics:=[{next(iter(MESSAGE_TYPES))}]\", or leave it out to record all of them")
        types = topic_types(topics)
        bag_dir = pathlib.Path(run_dir) / BAG_DIR
        if bag_dir.is_dir() and not any(bag_dir.iterdir()):
            bag_dir.rmdir()   # an empty folder made for the bag is taken
        if bag_dir.exists():
            raise ValueError(f"{bag_dir} exists and is not empty; a bag is never overwritten: choose another run_dir")

        self._bag = BagWriter(bag_dir, {"recorder": json.dumps({"topics": list(types),
                                                                "flush_period_s": flush_period_s})})
        try:
            self._bag.open()
        except OSError as error:   # run_dir, or a folder above it, is a file; or it may not be written
            raise ValueError(f"cannot create the bag {bag_dir} ({error.strerror}): give a run_dir that is a "
                             "directory this user may write, or a path where one can be made") from None
        names = {self.resolve_topic_name(topic): msgtype for topic, msgtype in types.items()}
        """Resolved name (in this node's namespace, as the bag holds it) -> its message type."""
        for name, msgtype in names.items():
            self._bag.add_topic(name, msgtype)
        self._bag.flush()   # metadata.yaml names every topic from the start
        self._flushed = self._bag.counts
        self._offered: dict[str, list[dict] | None] = {name: [] for name in names}
        """Topic -> every distinct QoS profile its publishers offered so far; ``None`` once its channel holds them."""
        self._last_ns = 0
        self._status = DiagnosticsPublisher(self, DIAGNOSTIC_NAME, str(bag_dir))
        self._by_topic = {name: create_subscription(
            self, ros_message_type(msgtype), name, lambda cdr, name=name: self._record(name, cdr), RECORDER_QOS,
            raw=True) for name, msgtype in names.items()}
        self._matched = {name: 0 for name in names}
        """Topic -> the publishers its subscription had matched when last counted."""
        self.create_timer(MATCH_CHECK_S, self._check_matches)
        self.create_timer(flush_period_s, self._flush)
        self.get_logger().info(f"recording {len(names)} topics into {bag_dir}, flushed every {flush_period_s} s")
        self._publish_status()

    def _record(self, topic: str, cdr: bytes) -> None:
        if not self._matched[topic]:   # its first message, before the timer counted its publishers: their QoS first
            self._check_matches()
        self._last_ns = max(self._last_ns, self.get_clock().now().nanoseconds)   # unindexed reads need log-time order
        self._bag.write_raw(topic, self._last_ns, cdr)

    def _check_matches(self) -> None:
        """Where a publisher came or went since the last count: the QoS profiles offered into the bag (those known
        by the topic's first message: :meth:`BagWriter.offer_qos`), and the news to the graph (one status for every
        topic that changed)."""
        changed = False
        for topic, subscription in self._by_topic.items():
            count = subscription.get_publisher_count()
            if count != self._matched[topic]:
                self._matched[topic], changed = count, True
                offered = self._offered[topic]
                if offered is None:
                    continue
                for info in self.get_publishers_info_by_topic(topic):
                    if (profile := offered_qos(info.qos_profile)) not in offered:
                        offered.append(profile)
                if not self._bag.offer_qos(topic, offered):
                    self._offered[topic] = None
        if changed:
            self._publish_status()

    def _flush(self) -> None:
        self._bag.flush()
        self._flushed = self._bag.counts
        self._publish_status()

    def _publish_status(self) -> None:
        """The :class:`RecorderStatus`: publishers matched per topic as last counted, and the messages as of the last
        flush."""
        status = RecorderStatus(dict(self._matched), self._flushed)
        self._status.publish(Health(OK, f"recording {len(self._matched)} topics", status.values()))

    def close_bag(self) -> None:
        """Close the bag (indexed summary, final metadata.yaml); the last thing the recorder does."""
        if self._bag is not None:
            counts = self._bag.counts
            self._bag.close()
            self._bag = None
            # rclpy's context may be shut down already (SIGINT, SIGTERM): a logger that has no /rosout publisher
            rclpy.logging.get_logger(f"{self.get_name()}.bag").info(
                "closed the bag: " + ", ".join(f"{t} {n}" for t, n in counts.items()))


def main(args: list[str] | None = None) -> None:
    run_node(RecorderNode, args, drain=True, release=RecorderNode.close_bag)


if __name__ == "__main__":
    main()
