"""Start h2df nodes as separate processes, exactly as ``ros2 run <pkg> <exe>`` would.

``ros2 run`` looks the package up in the ament index (``share/ament_index/
resource_index/packages/<pkg>`` under a prefix of ``AMENT_PREFIX_PATH``) and runs
the executable ``<prefix>/lib/<pkg>/<exe>``; the ``ros2`` CLI itself cannot be
installed from PyPI, so tests use this instead.
"""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager


def find_executable(package: str, executable: str) -> pathlib.Path:
    """``<prefix>/lib/<package>/<executable>`` for the prefix that the ament index names for ``package``."""
    from ament_index_python.packages import get_package_prefix

    path = pathlib.Path(get_package_prefix(package)) / "lib" / package / executable
    if not os.access(path, os.X_OK):
        raise FileNotFoundError(f"no executable {executable!r} in {path.parent}; was the workspace built?")
    return path


def ros_args(parameters: dict[str, object]) -> list[str]:
    """``--ros-args -p name:=value ...`` for ``parameters``."""
    args = ["--ros-args"]
    for name, value in parameters.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        args += ["-p", f"{name}:={text}"]
    return args


@contextmanager
def ros_run(package: str, executable: str, parameters: dict[str, object] | None = None,
            log_dir: pathlib.Path | None = None) -> Iterator[subprocess.Popen]:
    """Run a node process for the duration of the ``with`` block, then stop it with SIGINT.

    Its stdout and stderr go to ``log_dir/<executable>.log`` when given. The
    environment (ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE) is this process's.
    """
    command = [str(find_executable(package, executable)), *ros_args(parameters or {})]
    log = open(log_dir / f"{executable}.log", "w") if log_dir else subprocess.DEVNULL
    process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy())
    try:
        yield process
    finally:
        stop(process)
        if log_dir:
            log.close()


def stop(process: subprocess.Popen, timeout_s: float = 10.0) -> int:
    """Stop a node as Ctrl-C would (SIGINT), kill it if it does not end; return its exit status."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


def wait_until(condition: Callable[[], bool], timeout_s: float, spin: Callable[[], None] | None = None) -> bool:
    """Call ``spin`` (if given) until ``condition()`` holds or ``timeout_s`` passed; return ``condition()``."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        if spin is not None:
            spin()
        else:
            time.sleep(0.01)
    return condition()


