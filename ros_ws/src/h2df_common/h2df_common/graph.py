"""What every h2df node shares: topic names (from :mod:`h2df_common.topics`), the QoS of cycle-level topics,
parameter declaration and checking, the ``/diagnostics`` publisher, the sources' start gate and the node main loop.

With :mod:`h2df_common.executor`, the executor its main loop spins, it is the
only module of the pure packages that imports rclpy; the cores (signals, plant
models, objective, codec) never do.
"""

from __future__ import annotations

import gc
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.timer import Timer

from h2df_common.dds import WRITER_HEARTBEAT_S
from h2df_common.diagnostics import Health, values_of
from h2df_common.executor import LeanExecutor
from h2df_common.recorder_status import DIAGNOSTIC_NAME as RECORDER_DIAGNOSTIC_NAME
from h2df_common.recorder_status import RecorderStatus, describe_unmatched
from h2df_common.stop_signals import take_stop_signals
from h2df_common.topics import (  # noqa: F401  (re-exported for the nodes)
    ACTUATION_TOPIC, CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC)


CYCLE_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
"""Reliable, with a queue long enough that a lockstep run at full speed loses nothing."""


def create_publisher(node: Node, msg_type, topic: str, qos: QoSProfile | int):
    """``node.create_publisher`` without rclpy's default QoS-event handlers (why: :func:`create_subscription`)."""
    return node.create_publisher(msg_type, topic, qos,
                                 event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))


def create_subscription(node: Node, msg_type, topic: str, callback: Callable, qos: QoSProfile | int, *,
                        raw: bool = False):
    """``node.create_subscription`` without rclpy's default QoS-event handlers.

    rclpy gives every publisher and subscription two event handlers by default, which log a warning when an
    endpoint of incompatible QoS or type appears on the topic. Each is a waitable that the executor adds to its
    wait set and checks at every wake-up, in Python: on this 2-core machine they were 100 of the 335 µs an
    agent's executor took to wait once (``docs/graph.md``, Speed against the limit). The graph's endpoints go
    without them; the endpoint at the other end of an incompatible pair still warns (``ros2 topic echo`` does).
    """
    events = SubscriptionEventCallbacks(use_default_callbacks=False)
    return node.create_subscription(msg_type, topic, callback, qos, raw=raw, event_callbacks=events)


TYPE_HINTS = {bool: "true or false: {name}:=true", int: "a whole number: {name}:=3",
              float: "a float, with a decimal point: {name}:=1.0",
              str: "quoted text: -p '{name}:=\"VALUE\"' (a bare nan or inf reads as a number)",
              list: "a list: '{name}:=[a, b]'"}
"""How to write a parameter of each type on the command line, for the error when it came with another type."""
WAKE_S = 0.1
"""Longest the node's loop waits for work before it looks whether a stop signal came."""
PARAMETER_EVENTS_TOPIC = "/parameter_events"
"""Where every node publishes its parameter changes (rclpy's publisher, made with the node)."""
ACK_TIMEOUT_S = 2.0
"""Longest a stopping node, or a source that ran its cycles (:func:`finish`), waits for its subscribers to
acknowledge what it published; it goes on as soon as they did. A reliable publisher's data goes out at once, but a
subscriber the computer keeps waiting (the recorder at nice 10 with every core busy) can take longer than a moment
to acknowledge it: with 0.2 s, the last engine cycle of a source stopped by SIGINT was missing from the bag while
the selector's decision on it was there."""
DRAIN_QUIET_S = 0.2
DRAIN_LIMIT_S = 2.0
"""A draining node (the recorder) takes messages until none came for ``DRAIN_QUIET_S``, for at most
``DRAIN_LIMIT_S``: well inside the 5 s ``ros2 launch`` gives a node after SIGINT."""
START_CHECK_S = 0.02
"""How often a :class:`StartGate` looks whether the graph is ready."""
START_SETTLE_S = 0.5
"""How long the graph must stay ready before a :class:`StartGate` lets the first cycle through: discovery tells
of a node's endpoints one by one, and the source sees only one side of another node's matches (the recorder's
subscription matched a publisher; whether that publisher matched the recorder too, only its own node knows), so
the gate gives both sides this long to catch up."""
DIAGNOSTICS_QOS_DEPTH = 50
"""Queue of a diagnostics subscription: every node's status once a second, the recorder's more often."""
UNBOUNDED = {int: 2 ** 63 - 1, float: sys.float_info.max}
"""The upper end of a range without an upper bound, per type (ROS ranges have two ends)."""


def declare_parameter(node: Node, name: str, default, description: str, *,
                      bounds: tuple[float, float | None] | None = None, dynamic: bool = False):
    """Declare parameter ``name`` of ``node`` and return its value (an empty list default: a string array, read
    as ``[]`` when empty).

    Its descriptor carries ``description``, the inclusive ``bounds`` (upper ``None``: none) as its integer or
    floating-point range, and ``read_only`` unless ``dynamic`` (the node applies a change at run time): `ros2
    param describe` shows them, and `ros2 param set` refuses what they exclude. A value of another type, or
    outside ``bounds`` (NaN included), raises ``ValueError`` that says how to write it.
    """
    kind = type(default)
    descriptor = ParameterDescriptor(description=description, read_only=not dynamic)
    # With bounds it is declared without them first, so that a value outside them is refused in this module's words.
    declared = ParameterDescriptor(description=description) if bounds is not None else descriptor
    try:
        value = node.declare_parameter(name, Parameter.Type.STRING_ARRAY if default == [] else default, declared).value
    except InvalidParameterTypeException as error:
        raise ValueError(f"{error}; give {name} as {TYPE_HINTS[kind].format(name=name)}") from None
    if bounds is not None:
        low, high = kind(bounds[0]), UNBOUNDED[kind] if bounds[1] is None else kind(bounds[1])
        if not low <= value <= high:
            if bounds[1] is not None:
                within = f"in [{low}, {high}]"
            else:
                within = f">= {low}" if kind is int else f"finite and >= {low}"
            raise ValueError(f"parameter {name}={value} must be {within} ({description})")
        limits = {"from_value": low, "to_value": high}
        if kind is float:
            descriptor.floating_point_range = [FloatingPointRange(**limits)]
        else:
            descriptor.integer_range = [IntegerRange(**limits)]
        descriptor.type = node.describe_parameter(name).type
        node.set_descriptor(name, descriptor)
    return [] if value is None and kind is list else value


class DiagnosticsPublisher:
    """Publishes one node's :class:`~h2df_common.diagnostics.Health` on ``/diagnostics``, always under the same
    ``name`` and ``hardware_id`` (what the node runs or talks to)."""

    def __init__(self, node: Node, name: str, hardware_id: str) -> None:
        self._node = node
        self.name = name
        self.hardware_id = hardware_id
        self._publisher = create_publisher(node, DiagnosticArray, DIAGNOSTICS_TOPIC, 10)

    def publish(self, health: Health) -> None:
        """One ``DiagnosticArray`` with one status, stamped now; floats of ``health.values`` with 6 digits."""
        pairs = [KeyValue(key=key, value=f"{value:.6g}" if isinstance(value, float) else str(value))
                 for key, value in health.values.items()]
        status = DiagnosticStatus(level=bytes([health.level]), name=self.name, message=health.message,
                                  hardware_id=self.hardware_id, values=pairs)
        array = DiagnosticArray(status=[status])
        array.header.stamp = self._node.get_clock().now().to_msg()
        self._publisher.publish(array)


@dataclass(frozen=True)
class StartGateSettings:
    """A :class:`StartGate`'s parameters, declared on its node before the node makes any endpoint (so that
    :func:`check_parameters` knows them)."""

    min_subscribers: int
    wait_for_recorder: bool
    timeout_s: float

    @classmethod
    def declare(cls, node: Node, topic: str) -> StartGateSettings:
        """Declare ``min_subscribers`` (of ``topic``, the source's), ``wait_for_recorder`` and ``start_timeout_s`` on
        ``node``."""
        return cls(
            min_subscribers=declare_parameter(node, "min_subscribers", 1, f"subscribers of "
                                              f"{node.resolve_topic_name(topic)} to wait for "
                                              "before the first cycle", bounds=(0, None)),
            wait_for_recorder=declare_parameter(node, "wait_for_recorder", False, "hold the first cycle until a "
                                                "recorder matched every publisher of the graph"),
            timeout_s=declare_parameter(node, "start_timeout_s", 60.0, "longest wait for the subscribers and the "
                                        "recorder before the first cycle, s", bounds=(0.1, None)))


class StartGate:
    """Holds a source's first cycle (the plant node's, the bridge's) until the graph is ready for it, then calls
    ``start`` once.

    Ready means: ``min_subscribers`` subscriptions listen to ``publisher``'s
    topic and, with ``wait_for_recorder``, a recorder's
    :class:`~h2df_common.recorder_status.RecorderStatus` (on ``diagnostics`` in
    this node's namespace) says that it matched every publisher the graph lists
    on each topic it records, the source's own included, both for
    :data:`START_SETTLE_S` on end. However the nodes were started (the runner,
    ``ros2 launch``, by hand in any order), no subscriber and no recorded topic
    then misses the first cycle. Not ready after ``start_timeout_s``:
    ``TimeoutError`` naming what is missing, which :func:`run_node` turns into
    exit status 1.
    """

    def __init__(self, node: Node, publisher, start: Callable[[], None], settings: StartGateSettings) -> None:
        """Begin checking, with ``settings`` declared on ``node`` by :meth:`StartGateSettings.declare`."""
        self._node, self._publisher, self._start, self._settings = node, publisher, start, settings
        self.open = False
        """Whether the first cycle was let through."""
        self._recorder: RecorderStatus | None = None
        self._diagnostics = create_subscription(node, DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics,
                                                DIAGNOSTICS_QOS_DEPTH) if settings.wait_for_recorder else None
        self._deadline_s = time.monotonic() + settings.timeout_s
        self._ready_since_s: float | None = None
        self._timer = node.create_timer(START_CHECK_S, self._check)

    def waiting_for(self) -> str | None:
        """What the first cycle still waits for, in words; ``None`` when the graph is ready."""
        subscribers = self._publisher.get_subscription_count()
        wanted = self._settings.min_subscribers
        if subscribers < wanted:
            return f"{wanted} subscribers of {self._publisher.topic_name} ({subscribers} so far)"
        if not self._settings.wait_for_recorder:
            return None
        status = self._recorder
        unmatched = None if status is None else status.unmatched(
            {topic: self._node.count_publishers(topic) for topic in status.matched})
        if unmatched == {}:
            return None
        where = self._node.resolve_topic_name(DIAGNOSTICS_TOPIC)
        return f"a recorder on {where} that hears every publisher ({describe_unmatched(unmatched)})"

    def _on_diagnostics(self, array: DiagnosticArray) -> None:
        if array.status and array.status[0].name == RECORDER_DIAGNOSTIC_NAME:
            self._recorder = RecorderStatus.from_values(values_of(array))

    def _check(self) -> None:
        now_s = time.monotonic()
        missing = self.waiting_for()
        if missing is None:
            self._ready_since_s = self._ready_since_s or now_s
            if now_s - self._ready_since_s >= START_SETTLE_S:
                self._node.destroy_timer(self._timer)
                if self._diagnostics is not None:
                    self._node.destroy_subscription(self._diagnostics)
                self.open = True
                self._start()
            return
        self._ready_since_s = None
        if now_s > self._deadline_s:
            raise TimeoutError(f"{self._node.get_name()}: no first cycle after {self._settings.timeout_s} s of "
                               f"waiting for {missing}; start the missing nodes, or set min_subscribers or "
                               "wait_for_recorder:=false")


def check_parameters(node: Node) -> None:
    """``ValueError`` naming each parameter given to ``node`` (``-p``, a params file) that it does not declare,
    with the ones it does: rclpy would drop such a value silently, so a typo would go unnoticed.

    A node calls it once it declared its parameters, before it makes an endpoint, a socket or a file and before it
    logs, so that a typo leaves nothing behind but the error, which :func:`run_node` prints before it exits 2."""
    # rclpy keeps what was given for this node in its overrides only; there is no public accessor
    given = node._parameter_overrides
    unknown = sorted(name for name in given if not node.has_parameter(name))
    if unknown:
        declared = ", ".join(sorted(node.get_parameters_by_prefix("")))
        raise ValueError(f"{node.get_name()} has no parameter {', '.join(unknown)}; its parameters: {declared}")


def run_node(make_node: Callable[[], Node], args: list[str] | None = None, cycle_critical: bool = False,
             drain: bool = False, stop_producing: Callable[[Node], None] | None = None,
             last_status: Callable[[Node], None] | None = None,
             release: Callable[[Node], None] | None = None) -> None:
    """Create the node, run it until it is stopped, and exit: status 0; 2 if it could not be made; 1 if the graph its
    :class:`StartGate` waited for did not come.

    A ``ValueError`` or ``FileNotFoundError`` while the node is made (a bad
    parameter, a missing file) and a parameter it does not have
    (:func:`check_parameters`, which the node calls before it makes anything)
    are printed as one line and exit with status 2, before anything was
    published.

    It stops on SIGINT or SIGTERM (Ctrl-C, ``kill``, ``ros2 launch``'s
    shutdown), and when the node shuts rclpy down itself (a plant that ran its
    cycles). A signal that came before, while the executable still imported
    its modules (:mod:`h2df_common.stop_signals`), ends the process at once
    with status 0. The first signal ends the spin after the callback that runs; every
    later one, also one that lands during the shutdown (a terminal's Ctrl-C
    reaches a node under ``ros2 launch`` twice), is ignored. A node that
    publishes from a thread of its own (the bridge's receive loop) stops it
    first (``stop_producing``), so that nothing is published after the wait
    that follows. A node that publishes its status once a second publishes
    it once more (``last_status``), so that the bag ends with its final
    counters whenever the last of the periodic ones came. The node then waits
    until its subscribers acknowledged what it published (at most
    :data:`ACK_TIMEOUT_S`), with ``drain`` takes the messages already on their
    way to it, its timers stopped, until none came for :data:`DRAIN_QUIET_S` (at most
    :data:`DRAIN_LIMIT_S`; the recorder), and ``release`` finishes what the
    node holds (the recorder closes its bag); the process then exits 0,
    without a traceback, and without tearing its DDS participant down: Fast
    DDS 2.14's teardown can deadlock (a remote writer removed on a receive
    thread, holding the discovery mutex, waits for the event thread, which
    waits for that mutex in a liveliness check: eProsima/Fast-DDS#6502, open;
    it hung about one stop in a hundred in tests/test_graph_lifecycle.py).
    The other nodes see it leave when its lease ends (2 s,
    ``h2df_common/data/fastdds.xml``), as they see a killed node leave, and
    none of them has to take its endpoints' removal on a receive thread.

    ``cycle_critical`` (the agents and the selector, whose turnaround is a
    goal): everything made while the node was built (modules, models,
    rclpy) is moved out of the garbage collector's generations
    (``gc.freeze``) before it spins, so that no collection inside a cycle
    walks it (what that saves: docs/graph.md, Latency).
    """
    stopping = take_stop_signals()   # taken already by the executable's entry point, before its imports
    if stopping.requested:   # stopped while it was still being imported: nothing was made
        os._exit(0)

    def stop_requested() -> bool:   # asked before each callback: the first signal ends the spin after it
        return stopping.requested

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    executor = LeanExecutor()
    node = None
    status = 0
    try:
        node = make_node()
        wake = prepare_to_spin(node)
        executor.add_node(node)
        if cycle_critical:
            freeze_heap()
        while not stop_requested() and rclpy.ok():
            executor.run_ready(stop=stop_requested)
        wake.cancel()   # the drain below waits for a quiet spell
        if stop_producing is not None:
            stop_producing(node)
        if rclpy.ok():   # not after a source ran its cycles: it published its last status as it finished
            if last_status is not None:
                last_status(node)
            _settle(node, executor if drain else None)
    except ExternalShutdownException:
        pass
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        status = 2
    except TimeoutError as error:   # the graph it waited for did not come (StartGate)
        print(f"error: {error}", file=sys.stderr)
        status = 1
    finally:
        executor.shutdown()
        if node is not None and release is not None:
            release(node)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)   # no rclpy or DDS teardown (see above); no signal can land in the interpreter's own exit


def freeze_heap() -> None:
    """Move everything this process made so far (modules, models, rclpy) out of the garbage collector's
    generations (``gc.freeze``), so that no later collection walks it: a full collection of a process with torch
    and rclpy loaded (330,000 objects) takes about 0.3 s, a node's deadline or more."""
    gc.collect()
    gc.freeze()


def prepare_to_spin(node: Node) -> Timer:
    """Make ``node`` cheaper to wake, as :func:`run_node` spins it; the wake-up timer made.

    The default QoS-event handlers of the ``/parameter_events`` publisher that rclpy makes for every node go (the
    waitables :func:`create_subscription` keeps off the graph's own endpoints; the publisher still publishes every
    parameter change), and a timer of :data:`WAKE_S` on the steady clock wakes the executor, so that a wait
    without a timeout returns at least that often to look for a stop signal (with a timeout, rclpy's
    ``spin_once`` makes and destroys an rcl timer at every wait)."""
    for publisher in node.publishers:
        if publisher.topic_name == PARAMETER_EVENTS_TOPIC:
            for handler in publisher.event_handlers:
                node.remove_waitable(handler)
                handler.destroy()
            publisher.event_handlers = []
    return node.create_timer(WAKE_S, _no_work, clock=Clock(clock_type=ClockType.STEADY_TIME))


def _no_work() -> None:
    """The wake-up timer's callback: the loop around the executor does the looking."""


def finish(node: Node) -> None:
    """End a source that ran its cycles: once its subscribers acknowledged what it published (reliable QoS; at most
    :data:`ACK_TIMEOUT_S`) and the writers it took from could ask it what it received (two of their heartbeats), so
    that none of them waits for a reader that is gone when it stops (until the node's lease ends), shut its context
    down, which ends :func:`run_node` with exit status 0. Callable from any thread."""
    wait_for_acks(node, ACK_TIMEOUT_S)
    time.sleep(2 * WRITER_HEARTBEAT_S)
    node.context.try_shutdown()


def wait_for_acks(node: Node, timeout_s: float) -> None:
    """Wait until every subscriber acknowledged what ``node``'s publishers published, at most ``timeout_s`` in all."""
    end_s = time.monotonic() + timeout_s
    for publisher in node.publishers:
        publisher.wait_for_all_acked(Duration(seconds=max(0.0, end_s - time.monotonic())))


def _settle(node: Node, executor: LeanExecutor | None) -> None:
    """After a stop signal: the node's publishers acknowledged, and with an ``executor`` the messages on their way
    to the node taken (see :func:`run_node`), none of its timers run meanwhile."""
    wait_for_acks(node, ACK_TIMEOUT_S)
    if executor is None:
        return
    for timer in node.timers:   # a timer is no message: the recorder's, every 0.1 s, kept each drain to its limit
        timer.cancel()
    end_s = time.monotonic() + DRAIN_LIMIT_S
    while time.monotonic() < end_s:
        if not executor.run_ready(timeout_sec=DRAIN_QUIET_S):
            return
