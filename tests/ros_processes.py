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
