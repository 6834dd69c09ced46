"""Start h2df nodes as separate processes, exactly as ``ros2 run <pkg> <exe>`` would.

``ros2 run`` looks the package up in the ament index (``share/ament_index/
resource_index/packages/<pkg>`` under a prefix of ``AMENT_PREFIX_PATH``) and runs
the executable ``<prefix>/lib/<pkg>/<exe>``. The ``ros2`` CLI and ``launch`` are
not on PyPI, so the demo, the ``h2df`` commands that drive a graph, and the
tests start nodes with this module instead; on a full ROS 2 install the launch
files of this package start the same executables.
"""

from __future__ import annotations

import json
import os
import pathlib
import random
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager


def find_executable(package: str, executable: str) -> pathlib.Path:
    """``<prefix>/lib/<package>/<executable>`` for the prefix that the ament index names for ``package``."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = get_package_prefix(package)
    except PackageNotFoundError:
        raise FileNotFoundError(f"package {package!r} is not on AMENT_PREFIX_PATH; "
                                "run `make setup` and `source env.sh`") from None
    path = pathlib.Path(prefix) / "lib" / package / executable
    if not os.access(path, os.X_OK):
        raise FileNotFoundError(f"no executable {executable!r} in {path.parent}; run `make setup` to rebuild")
    return path


def ros_args(parameters: dict[str, object], params_file: str | pathlib.Path | None = None,
             node_name: str | None = None, namespace: str = "") -> list[str]:
    """``--ros-args [-r __node:=NAME] [-r __ns:=NAMESPACE] [--params-file FILE] -p name:=value ...``.

    ``node_name`` renames the node (so that it reads the section of that name
    in a parameter YAML, as ``agent_ppo`` does); ``namespace`` puts it and its
    (relative) topics there; ``parameters`` come after the
    file and win over it, each value as :func:`parameter_text`.
    """
    args = ["--ros-args"]
    if node_name:
        args += ["-r", f"__node:={node_name}"]
    if namespace:
        args += ["-r", f"__ns:={namespace}"]
    if params_file:
        args += ["--params-file", str(params_file)]
    for name, value in parameters.items():
        args += ["-p", f"{name}:={parameter_text(value)}"]
    return args


def parameter_text(value: object) -> str:
    """``value`` as the text that rcl reads back as YAML of the same type, in a ``-p`` or a parameter file: JSON (a
    string quoted, so that ``"nan"``, ``"1e5"`` or ``""`` stay strings; a tuple as a list)."""
    return json.dumps(list(value) if isinstance(value, tuple) else value, default=str)


EPHEMERAL_PORTS = pathlib.Path("/proc/sys/net/ipv4/ip_local_port_range")
"""Linux's range of the ports it gives a socket bound to port 0, or one that sends before it is bound."""


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free now, above the range the system hands out on its own
    (:data:`EPHEMERAL_PORTS`), so that it stays free until the node it is meant for binds it. A port of that range,
    free a moment ago, was taken by another socket first (a DDS participant starting in the meantime opens a few)
    and the bridge could not bind it; below the range lie DDS's own ports (7400 + 250 x domain). Where the range is
    not known, or no port above it is free, the system's choice."""
    try:
        first_above = int(EPHEMERAL_PORTS.read_text().split()[1]) + 1
    except (OSError, IndexError, ValueError):
        first_above = 65536
    candidates = list(range(first_above, 65536))
    random.SystemRandom().shuffle(candidates)   # two runs that start together try different ports first
    for port in candidates:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def stop(process: subprocess.Popen, timeout_s: float = 10.0) -> int:
    """Stop a process as Ctrl-C would (SIGINT), kill it if it does not end; return its exit status."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


@contextmanager
def running(command: list[str], log_path: pathlib.Path | None = None, nice: int = 0,
            realtime_priority: int = 0) -> Iterator[subprocess.Popen]:
    """Run ``command`` for the duration of the ``with`` block, then stop it.

    Its stdout and stderr go to ``log_path`` when given. It inherits this
    process's environment (ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE, ...).
    The priorities are set just after it started, before it made its threads
    (which inherit them): ``nice`` > 0 lowers its CPU priority by that much
    (as ``nice -n``), so that on a busy computer the processes at the usual
    priority get the cores first; ``realtime_priority`` > 0 runs it under the
    real-time scheduler (SCHED_FIFO, as ``chrt -f``) at that priority, ahead
    of every ordinary process, where this process may (root or CAP_SYS_NICE;
    else it warns and the command runs at the usual priority).
    """
    log = open(log_path, "w") if log_path else subprocess.DEVNULL
    try:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy())
        if nice:
            os.setpriority(os.PRIO_PROCESS, process.pid, os.getpriority(os.PRIO_PROCESS, 0) + nice)
        if realtime_priority:
            try:
                os.sched_setscheduler(process.pid, os.SCHED_FIFO, os.sched_param(realtime_priority))
            except PermissionError:
                print(f"warning: no permission for the real-time scheduler; {pathlib.Path(command[0]).name} runs "
                      "at the usual priority (run as root or give the interpreter CAP_SYS_NICE for lower latency)",
                      file=sys.stderr)
        try:
            yield process
        finally:
            stop(process)
    finally:
        if log_path:
            log.close()


def ros_run(package: str, executable: str, parameters: dict[str, object] | None = None,
            log_dir: pathlib.Path | None = None, params_file: str | pathlib.Path | None = None,
            node_name: str | None = None, nice: int = 0):
    """``ros2 run package executable --ros-args ...`` as a context manager (see :func:`running`, :func:`ros_args`).

    The log goes to ``log_dir/<node_name or executable>.log`` when ``log_dir`` is given.
    """
    command = [str(find_executable(package, executable)), *ros_args(parameters or {}, params_file, node_name)]
    return running(command, log_dir / f"{node_name or executable}.log" if log_dir else None, nice)
