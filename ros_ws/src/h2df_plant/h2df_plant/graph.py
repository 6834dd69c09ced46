"""What every h2df node shares: topic names (from :mod:`h2df_plant.topics`), the QoS of cycle-level topics,
parameter declaration, the ``/diagnostics`` publisher and the node main loop.

This is the only module of the pure packages that imports rclpy; the cores
(signals, plant models, objective, codec) never do.
"""

from __future__ import annotations

import gc
import sys
from collections.abc import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from h2df_plant.diagnostics import Health
from h2df_plant.topics import (  # noqa: F401  (re-exported for the nodes)
    ACTUATION_TOPIC, CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC)


CYCLE_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
"""Reliable, with a queue long enough that a lockstep run at full speed loses nothing."""


TYPE_HINTS = {bool: "true or false: {name}:=true", int: "a whole number: {name}:=3",
              float: "a float, with a decimal point: {name}:=1.0",
              str: "quoted text: -p '{name}:=\"VALUE\"' (a bare nan or inf reads as a number)",
              list: "a list: '{name}:=[a, b]'"}
"""How to write a parameter of each type on the command line, for the error when it came with another type."""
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
    """Publishes one node's :class:`~h2df_plant.diagnostics.Health` on ``/diagnostics``, always under the same
    ``name`` and ``hardware_id`` (what the node runs or talks to)."""

    def __init__(self, node: Node, name: str, hardware_id: str) -> None:
        self._node = node
        self.name = name
        self.hardware_id = hardware_id
        self._publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)

    def publish(self, health: Health) -> None:
        """One ``DiagnosticArray`` with one status, stamped now; floats of ``health.values`` with 6 digits."""
        pairs = [KeyValue(key=key, value=f"{value:.6g}" if isinstance(value, float) else str(value))
                 for key, value in health.values.items()]
        status = DiagnosticStatus(level=bytes([health.level]), name=self.name, message=health.message,
                                  hardware_id=self.hardware_id, values=pairs)
        array = DiagnosticArray(status=[status])
        array.header.stamp = self._node.get_clock().now().to_msg()
        self._publisher.publish(array)


def run_node(make_node: Callable[[], Node], args: list[str] | None = None, cycle_critical: bool = False) -> None:
    """Create the node, spin it until Ctrl-C or shutdown, and exit.

    A ``ValueError`` or ``FileNotFoundError`` while the node is made (a bad
    parameter, a missing file) is printed as one line and exits with status 2,
    before anything was published.

    ``cycle_critical`` (the agents and the selector, whose turnaround is a
    goal): everything made while the node was built (modules, models,
    rclpy) is moved out of the garbage collector's generations
    (``gc.freeze``) before it spins, so that no collection inside a cycle
    walks it (what that saves: docs/graph.md, Latency).
    """
    rclpy.init(args=args)
    node = None
    status = 0
    try:
        node = make_node()
        if cycle_critical:
            gc.collect()
            gc.freeze()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        status = 2
    except RuntimeError:
        if rclpy.ok():
            raise
        # Ctrl-C or SIGTERM landed while rclpy was taking a message: the context is already shut down, a clean stop.
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(status)
