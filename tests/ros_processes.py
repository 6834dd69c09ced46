"""What the integration tests use to run nodes: `ros2 run` as h2df_bringup.processes does it, and waiting."""

from __future__ import annotations

import pathlib
import sys
import time
from collections.abc import Callable

from h2df_bringup.processes import find_executable, free_udp_port, ros_run, stop  # noqa: F401  (re-exported)

H2DF = str(pathlib.Path(sys.executable).parent / "h2df")
"""The h2df command of this environment, as a user runs it."""


def wait_until(condition: Callable[[], bool], timeout_s: float, spin: Callable[[], None] | None = None) -> bool:
    """Call ``spin`` (if given) until ``condition()`` holds or ``timeout_s`` passed; return ``condition()``."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        if spin is not None:
            spin()
        else:
            time.sleep(0.01)
    return condition()


class LatePublisher:
    """A publisher whose messages may wait: each goes out at the first :meth:`publish_due` after its delay passed."""

    def __init__(self, publisher) -> None:
        self.publisher = publisher
        self.waiting: list[tuple[float, object]] = []
        """Messages not published yet: (when each is due, the message)."""

    def publish(self, message, delay_s: float = 0.0) -> None:
        self.waiting.append((time.monotonic() + delay_s, message))
        self.publish_due()

    def spin(self, node) -> None:
        """Spin ``node`` once, briefly while a message waits, then publish the messages due."""
        import rclpy   # here: the cores' tests use this module in a Python without rclpy

        rclpy.spin_once(node, timeout_sec=0.005 if self.waiting else 0.05)
        self.publish_due()

    def publish_due(self) -> None:
        now = time.monotonic()
        for entry in [entry for entry in self.waiting if entry[0] <= now]:
            self.publisher.publish(entry[1])
            self.waiting.remove(entry)
