"""What a SIGKILLed subscriber costs the publisher that still sends to it: with ROS's LOCALHOST range and Fast DDS's
defaults (shared memory and UDP, a 20 s participant lease), the same with h2df's network profile (a 2 s lease, a
50 ms writer heartbeat; h2df_common/data/fastdds_network.xml), and with h2df's DDS (UDP on loopback only, the same
lease and heartbeat; h2df_common/data/fastdds.xml).

Per trial, three processes on loopback in a domain of their own: a publisher of ``EngineCycle`` at 100 Hz (the
graph's engine-cycle writer, reliable, a queue of 50), a subscriber that lives and one that is SIGKILLed
``--before-s`` after both matched. The publisher times every ``publish()`` call and notes when it stopped counting
the dead subscriber (its participant lease ran out), for ``--after-s`` after the kill, while the bench counts how
often a shared-memory port of the trial's domain was made anew (a file ``/dev/shm/fastrtps_port<N>`` whose inode
changed): the rebuilds of the dead reader's port that the writer does inside ``publish()`` until the dead one is
dropped. Measured per configuration: port rebuilds after the kill, publishes above 5 ms (and the largest) before and
after the kill, and when the dead one was dropped. How long a rebuild takes depends on the load; how many there are
does not.

    python bench/bench_dead_reader.py [--trials 2] [--before-s 2] [--after-s 12] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

from h2df_common.dds import FAST_DDS, NETWORK_PROFILE, loopback_environment

from timing import machine, write_result

DDS_SETTINGS = {
    "fast_dds_default": {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"},
    "lease_2s_shared_memory": {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                               "FASTRTPS_DEFAULT_PROFILES_FILE": str(NETWORK_PROFILE)},
    "h2df": loopback_environment(FAST_DDS),
}
"""Each DDS configuration measured, as environment variables: ROS's LOCALHOST range with Fast DDS's defaults
(shared memory and UDP, a 20 s lease); the same with h2df's network profile (the 2 s lease, the 50 ms heartbeat);
h2df's (UDP on loopback only, the same lease and heartbeat). A variable a configuration leaves out is unset."""
TOPIC = "bench/dead_reader"
DDS_VARIABLES = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE")
SHM = pathlib.Path("/dev/shm")
PORT_BASE, PORTS_PER_DOMAIN = 7400, 250
"""Fast DDS's ports: a domain's lie in PORT_BASE + PORTS_PER_DOMAIN x domain and the PORTS_PER_DOMAIN after; its
shared-memory ports have the same numbers."""
PERIOD_S = 0.01
SLOW_S = 0.005
"""A publish slower than this is counted."""
MAX_LISTED = 30
"""Slow publishes after the kill listed by when they came (all are counted)."""


def publisher(after_s: float, kill_file: pathlib.Path) -> None:
    """Publish until ``after_s`` after the kill (its time, monotonic, written to ``kill_file`` by the bench); print
    the publish durations as JSON."""
    import rclpy
    from h2df_msgs.msg import EngineCycle
    from h2df_common.graph import CYCLE_QOS

    rclpy.init()
    node = rclpy.create_node("bench_dead_reader_publisher")
    writer = node.create_publisher(EngineCycle, TOPIC, CYCLE_QOS)
    while writer.get_subscription_count() < 2:
        rclpy.spin_once(node, timeout_sec=0.05)
    print("ready", flush=True)
    durations, dropped_s, k = [], None, 0
    while not kill_file.exists() or time.monotonic() < float(kill_file.read_text()) + after_s:
        start = time.monotonic()
        writer.publish(EngineCycle(cycle=k))
        durations.append((start, time.monotonic() - start))
        if dropped_s is None and writer.get_subscription_count() < 2:
            dropped_s = time.monotonic()
        k += 1
        time.sleep(PERIOD_S)
    print(json.dumps({"durations": durations, "dropped_s": dropped_s}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


def subscriber() -> None:
    """Take the publisher's messages until stopped."""
    import rclpy
    from h2df_msgs.msg import EngineCycle
    from h2df_common.graph import CYCLE_QOS
    from rclpy.executors import ExternalShutdownException

    rclpy.init()
    node = rclpy.create_node(f"bench_dead_reader_subscriber_{os.getpid()}")
    node.create_subscription(EngineCycle, TOPIC, lambda _: None, CYCLE_QOS)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


def port_inodes(domain: int) -> dict[str, int]:
    """The shared-memory ports of ``domain`` now: file name -> inode."""
    low = PORT_BASE + PORTS_PER_DOMAIN * domain
    inodes = {}
    for entry in os.scandir(SHM):
        number = entry.name.removeprefix("fastrtps_port")
        if number != entry.name and number.isdigit() and low <= int(number) < low + PORTS_PER_DOMAIN:
            try:
                inodes[entry.name] = entry.inode()
            except FileNotFoundError:
                pass
    return inodes


def count_rebuilds(domain: int, until_s: float) -> int:
    """How often a shared-memory port of ``domain`` got a new inode until ``until_s`` (monotonic), looking every
    10 ms."""
    seen, rebuilds = port_inodes(domain), 0
    while time.monotonic() < until_s:
        time.sleep(0.01)
        now = port_inodes(domain)
        rebuilds += sum(1 for name, inode in now.items() if name in seen and seen[name] != inode)
        seen.update(now)
    return rebuilds


def trial(settings: dict[str, str], before_s: float, after_s: float, work: pathlib.Path, domain: int) -> dict:
    """One trial with the DDS ``settings``: the port rebuilds and the publisher's slow publishes before and after the
    kill, and when it dropped the dead subscriber (seconds after the kill; None: not within ``after_s``)."""
    env = {name: value for name, value in os.environ.items() if name not in DDS_VARIABLES}
    env.update(settings, ROS_DOMAIN_ID=str(domain))
    kill_file = work / f"kill-{domain}"
    me = [sys.executable, __file__]
    living, dying = (subprocess.Popen([*me, "--role", "subscriber"], env=env) for _ in range(2))
    writer = subprocess.Popen([*me, "--role", "publisher", "--after-s", str(after_s), "--kill-file", str(kill_file)],
                              env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "ready"
        time.sleep(before_s)
        killed_s = time.monotonic()
        dying.send_signal(signal.SIGKILL)
        kill_file.with_suffix(".part").write_text(repr(killed_s))
        kill_file.with_suffix(".part").rename(kill_file)   # whole, as the publisher reads it
        rebuilds = count_rebuilds(domain, killed_s + after_s)
        result = json.loads(writer.stdout.readline())
    finally:
        writer.wait(30)
        for process in (living, dying):
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
            process.wait(10)
    before = [d for t, d in result["durations"] if t < killed_s]
    after = [(t - killed_s, d) for t, d in result["durations"] if t >= killed_s]
    slowest_s, slowest = max(after, key=lambda pair: pair[1])
    return {"port_rebuilds_after_kill": rebuilds,
            "slow_publishes_before_kill": sum(d > SLOW_S for d in before), "publishes_before_kill": len(before),
            "max_ms_before_kill": round(max(before) * 1e3, 1),
            "slow_publishes_after_kill": sum(d > SLOW_S for _, d in after), "publishes_after_kill": len(after),
            "max_ms_after_kill": round(slowest * 1e3, 1), "slowest_after_kill_s": round(slowest_s, 2),
            "slow_after_kill_s": [round(t, 2) for t, d in after if d > SLOW_S][:MAX_LISTED],
            "dropped_after_s": None if result["dropped_s"] is None else round(result["dropped_s"] - killed_s, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=2, help="trials per DDS configuration")
    parser.add_argument("--before-s", type=float, default=2.0, help="seconds from both matched to the kill")
    parser.add_argument("--after-s", type=float, default=12.0, help="seconds measured after the kill")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json")
    parser.add_argument("--role", choices=("publisher", "subscriber"), help=argparse.SUPPRESS)
    parser.add_argument("--kill-file", type=pathlib.Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "publisher":
        return publisher(args.after_s, args.kill_file)
    if args.role == "subscriber":
        return subscriber()
    work = pathlib.Path(os.environ.get("TMPDIR", "/tmp")) / f"bench_dead_reader_{os.getpid()}"
    work.mkdir()
    result = {"machine": machine(), "slow_ms": SLOW_S * 1e3, "period_ms": PERIOD_S * 1e3, "trials": {}}
    for i in range(args.trials):
        for j, (name, settings) in enumerate(DDS_SETTINGS.items()):
            domain = 150 + (os.getpid() + len(DDS_SETTINGS) * i + j) % 80   # a domain and a kill file of its own
            figures = trial(settings, args.before_s, args.after_s, work, domain)
            result["trials"].setdefault(name, []).append(figures)
            print(f"{name} trial {i}: {figures}", flush=True)
    write_result(result, args.json)


if __name__ == "__main__":
    main()
