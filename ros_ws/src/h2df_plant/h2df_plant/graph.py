"""What every h2df node shares: topic names (from :mod:`h2df_plant.topics`), the QoS of cycle-level topics, stamps, and the node main loop.

This is the only module of the pure packages that imports rclpy; the cores
(signals, plant models, objective, codec) never do.
"""

from __future__ import annotations

import gc
import sys
from collections.abc import Callable

import rclpy
from builtin_interfaces.msg import Time
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from h2df_plant.topics import (  # noqa: F401  (re-exported for the nodes)
    ACTUATION_TOPIC, CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC)


CYCLE_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
"""Reliable, with a queue long enough that a lockstep run at full speed loses nothing."""


def stamp_from_ns(nanoseconds: int) -> Time:
    """A ``builtin_interfaces/Time`` for an absolute time in nanoseconds."""
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def ns_from_stamp(stamp: Time) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time``."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def run_node(make_node: Callable[[], Node], args: list[str] | None = None, cycle_critical: bool = False) -> None:
    """Create the node, spin it until Ctrl-C or shutdown, and exit.

    A ``ValueError`` or ``FileNotFoundError`` while the node is made (a bad
    parameter, a missing file) or a parameter of the wrong type is printed as
    one line and exits with status 2, before anything was published.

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
    except ParameterException as error:
        print(f"error: {error}; give the value in the parameter's type (a float with a decimal point, 1.0; "
              "a string that reads as a number quoted, 'name:=\"nan\"')", file=sys.stderr)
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
