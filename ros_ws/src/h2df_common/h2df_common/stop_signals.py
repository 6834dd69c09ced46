"""A node process's stop signals, taken from its first moment.

A node's executable imports rclpy, NumPy and the messages before its node is made, a second or more while a
whole graph starts at once; a Ctrl-C then (a launch stopped as soon as it started) would end each node with
``KeyboardInterrupt``'s traceback. So each executable's entry point (:func:`node_executable`) takes SIGINT and
SIGTERM before it imports its node's module, and :func:`h2df_common.graph.run_node` takes the same request:
a stop that came while the node was still being imported ends the process at once, with status 0.

This module imports nothing heavy, so that the signals are taken within milliseconds of the interpreter's start.
"""

from __future__ import annotations

import importlib
import signal
from collections.abc import Callable

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""What stops a node: Ctrl-C, and ``kill`` or launch's escalation."""


class StopRequest:
    """A stop signal's handler, and whether one came: a plain attribute set, no lock taken. A second signal can land
    while the handler of the first still runs (two Ctrl-Cs at once); with a ``threading.Event`` the second handler
    waited for the lock the first one held, in the same thread, and the node hung until it was killed."""

    def __init__(self) -> None:
        self.requested = False

    def __call__(self, *_) -> None:
        self.requested = True


_taken: StopRequest | None = None


def take_stop_signals() -> StopRequest:
    """From now on, SIGINT and SIGTERM set the request returned; every call in this process returns the same one."""
    global _taken
    if _taken is None:
        _taken = StopRequest()
        for stop_signal in STOP_SIGNALS:
            signal.signal(stop_signal, _taken)
    return _taken


def node_executable(module: str) -> Callable[[], None]:
    """The entry point of a node's executable: it takes the stop signals, then imports ``module`` and calls its
    ``main()`` (which runs the node with :func:`h2df_common.graph.run_node`)."""

    def run() -> None:
        take_stop_signals()
        importlib.import_module(module).main()

    return run
