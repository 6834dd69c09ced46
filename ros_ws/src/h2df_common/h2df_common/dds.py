"""How an h2df process talks DDS on one computer: Fast DDS over UDP on 127.0.0.1 only, no shared memory, a 2 s
participant lease (``data/fastdds.xml`` says why). Pure: it only names environment variables.

``python -m h2df_common.dds`` prints them as ``export`` lines (``env.sh`` evaluates them); the tests and the benches
put :func:`loopback_environment` into ``os.environ`` before any rclpy starts.
"""

from __future__ import annotations

import os
import pathlib
import shlex

PROFILE = pathlib.Path(__file__).resolve().parent / "data" / "fastdds.xml"
"""The participant profile for one computer: UDP on loopback, the 2 s lease."""
NETWORK_PROFILE = PROFILE.with_name("fastdds_network.xml")
"""The profile for a graph over several computers: the 2 s lease and the writers' heartbeat of :data:`PROFILE`, the
transports of ROS's discovery range (docs/graph.md)."""
FAST_DDS = "rmw_fastrtps_cpp"
WRITER_HEARTBEAT_S = 0.05
"""How often a reliable writer under either profile asks its readers what they received (``heartbeatPeriod``): a
reader acknowledges a message, or asks for a lost one again, only when its writer asks, not as it takes it."""


def loopback_environment(rmw: str | None = None) -> dict[str, str]:
    """The variables that keep a process's DDS on this computer's loopback: with Fast DDS (``rmw``, default
    ``$RMW_IMPLEMENTATION`` or Fast DDS) the profile :data:`PROFILE`, which ROS applies as it is under
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT``; with another middleware, which ignores the profile, ROS's own
    ``LOCALHOST`` range."""
    if (rmw or os.environ.get("RMW_IMPLEMENTATION") or FAST_DDS) != FAST_DDS:
        return {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    return {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT", "FASTRTPS_DEFAULT_PROFILES_FILE": str(PROFILE)}


if __name__ == "__main__":
    for name, value in loopback_environment().items():
        print(f"export {name}={shlex.quote(value)}")
