"""Every core runs without ROS: each module of the packages and of training, except the node shells and the few
modules that drive the graph, imports in a Python where rclpy and the generated message packages cannot be
imported, and the virtual MABX, the bag path and the h2df command run there."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

pytestmark = pytest.mark.graph

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = (*sorted((ROOT / "ros_ws" / "src").glob("*/h2df_*")), ROOT / "training" / "h2df_training")
ROS_EDGES = {
    "h2df_common.graph": "what the nodes share: QoS, parameters, diagnostics, the main loop",
    "h2df_common.executor": "the executor the main loop spins",
    "h2df_bringup.rig.run": "starts the graph and watches it",
    "h2df_bringup.rig.watch": "watches the graph as a node of it",
    "h2df_training.sysid": "drives the rig as a node of the graph",
}
"""The modules besides the node shells (``*_node``) that are ROS by design, and why."""
BLOCKER = """
import json, sys
BLOCKED = {"rclpy", "rosidl_runtime_py", "h2df_msgs", "builtin_interfaces", "diagnostic_msgs", "std_msgs",
           "rcl_interfaces"}


class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} may not be imported here")


sys.meta_path.insert(0, Blocker())
"""
"""Code that makes rclpy and every generated ROS message package unimportable in the process it runs in."""


def modules() -> list[str]:
    """Every module of the h2df packages and of training, by its dotted name."""
    names = []
    for package in PACKAGES:
        for path in sorted(package.rglob("*.py")):
            names.append(".".join(path.relative_to(package.parent).with_suffix("").parts).removesuffix(".__init__"))
    return names


def without_ros(code: str, *args: str) -> subprocess.CompletedProcess:
    """Run ``code`` after :data:`BLOCKER` in a new Python, with ``args`` as its ``sys.argv[1:]``."""
    return subprocess.run([sys.executable, "-c", BLOCKER + code, *args], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


def failed_imports(names: list[str]) -> dict[str, str]:
    """Module name -> the error of importing it without ROS, for those that failed."""
    result = without_ros("""
import importlib
failed = {}
for name in sys.argv[1:]:
    try:
        importlib.import_module(name)
    except Exception as error:
        failed[name] = f"{type(error).__name__}: {error}"
print(json.dumps(failed))
""", *names)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_every_core_module_imports_without_rclpy():
    names = modules()
    assert set(ROS_EDGES) <= set(names), "a ROS edge listed here no longer exists"
    nodes = [name for name in names if name.endswith("_node")]
    cores = [name for name in names if name not in ROS_EDGES and name not in nodes]
    assert len(cores) > 40 and "h2df_agent.selector_core" in cores and "h2df_mabx_bridge.bridge_core" in cores
    assert failed_imports(cores) == {}
    assert set(failed_imports(["h2df_common.graph", *nodes])) == {"h2df_common.graph", *nodes}   # the blocker blocks


def test_the_virtual_mabx_the_bag_path_and_the_h2df_command_run_without_rclpy(tmp_path):
    result = without_ros("""
import socket
from h2df_mabx_bridge import virtual_mabx
host = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
host.bind(("127.0.0.1", 0))
status = virtual_mabx.run_plain(["--port", "0", "--clock", "lockstep", "--deadline-s", "0.01", "--cycles", "5",
                                 "--host-address", "127.0.0.1", "--host-port", str(host.getsockname()[1]),
                                 "--status-period-s", "0.05"])
assert status == 0, status

from h2df_common.bag import BagWriter, read_messages
from h2df_common.msgtypes import message_class
from h2df_common.stamps import stamp_from_ns
from h2df_common.topics import MESSAGE_TYPES, REFERENCE_TOPIC
LoadReference, Header = message_class(MESSAGE_TYPES[REFERENCE_TOPIC]), message_class("std_msgs/msg/Header")
with BagWriter(sys.argv[1]) as bag:
    bag.add_topic(REFERENCE_TOPIC, MESSAGE_TYPES[REFERENCE_TOPIC])
    for k in range(3):
        bag.write(REFERENCE_TOPIC, k, LoadReference(header=Header(stamp=stamp_from_ns(k), frame_id=""), cycle=k,
                                                    origin=0, imep_ref_bar=6.5))
print([message.cycle for _, _, message in read_messages(sys.argv[1])])

from h2df_training import cli
assert cli.main(["data", "info", sys.argv[1]]) == 0
""", str(tmp_path / "bag"))
    assert result.returncode == 0, result.stderr
    assert "cycles=5 " in result.stdout and "[0, 1, 2]" in result.stdout.splitlines()
    assert "/h2df/reference" in result.stdout.split("[0, 1, 2]")[-1]   # what h2df data info printed
