"""The recorder's figures: how many messages a second it records, and what a SIGKILL costs it.

(a) Throughput. For each of ``--rates``, this process publishes
``--messages`` ``EngineCycle`` messages on ``/h2df/engine_cycle``
(``CYCLE_QOS``) at that rate to a fresh recorder process, and counts what the
bag kept. The bag writer alone (``BagWriter.write_raw`` of the same CDR
bytes, flushed every 2,000 messages) is timed too: the ceiling without DDS.

(b) SIGKILL. The GRU plant (lockstep, 0.02 s deadline: about 50 cycles/s)
and a recorder run as processes, and this process listens to
``/h2df/engine_cycle`` too; 2 to 4 s (at random) after the first cycle the
recorder is killed with SIGKILL. Per kill: whether the bag opened without
recovery, seconds lost (kill time - publish stamp of the last cycle in the
bag), cycles lost (received here before the kill, absent from the bag) and
their CDR bytes. Goal: at most 1 s lost.

    python bench/bench_recorder.py [--kills 5] [--rates 2000 5000 10000] [--messages 10000] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import signal
import tempfile
import time

import numpy as np
import rclpy
from h2df_bringup.processes import ros_run
from h2df_msgs.msg import EngineCycle
from h2df_common.bag import BagWriter, bag_message_counts, read_messages, recover_bag
from h2df_common.graph import CYCLE_QOS, ENGINE_CYCLE_TOPIC, create_publisher, create_subscription
from h2df_plant.gru import DEFAULT_PLANT_DIR
from h2df_common.stamps import ns_from_stamp
from h2df_common.topics import MESSAGE_TYPES
from rclpy.serialization import serialize_message
from tqdm import tqdm

from timing import best_seconds, machine, write_result

GOALS = {"seconds_lost_max": 1.0}


def spin_until(node, condition, timeout_s: float) -> bool:
    """Spin ``node`` until ``condition()`` holds or ``timeout_s`` passed; return ``condition()``."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.01)
    return condition()


def recorded_count(bag: pathlib.Path) -> int:
    return bag_message_counts(bag, [ENGINE_CYCLE_TOPIC])[ENGINE_CYCLE_TOPIC] if (bag / "metadata.yaml").is_file() else 0


def recorded_at_rate(node, rate_per_s: float, messages: int, run_dir: pathlib.Path) -> dict:
    """Publish ``messages`` EngineCycles at ``rate_per_s`` to a recorder process; what its bag kept."""
    run_dir.mkdir()
    publisher = create_publisher(node, EngineCycle, ENGINE_CYCLE_TOPIC, CYCLE_QOS)
    message = EngineCycle(cycle=0, imep_bar=6.0)
    with ros_run("h2df_bringup", "recorder_node", {"run_dir": str(run_dir), "topics": [ENGINE_CYCLE_TOPIC]}, run_dir):
        assert spin_until(node, lambda: publisher.get_subscription_count() >= 1, 30.0), "the recorder did not start"
        time.sleep(0.5)   # let discovery settle
        start = time.perf_counter()
        for k in range(messages):
            message.cycle = k
            publisher.publish(message)
            while time.perf_counter() - start < (k + 1) / rate_per_s:
                pass
        publish_s = time.perf_counter() - start
        last, stable_since = -1, time.monotonic()
        while time.monotonic() - stable_since < 1.5:   # until the bag stops growing
            count = recorded_count(run_dir / "bag")
            if count != last:
                last, stable_since = count, time.monotonic()
            time.sleep(0.1)
    node.destroy_publisher(publisher)
    recorded = len(list(read_messages(run_dir / "bag", [ENGINE_CYCLE_TOPIC])))
    return {"rate_per_s": rate_per_s, "published": messages, "published_per_s": messages / publish_s,
            "recorded": recorded, "lost": messages - recorded}


def throughput(node, rates: list[float], messages: int, work_dir: pathlib.Path) -> dict:
    """What the recorder keeps at each publishing rate, and the messages per second of the bag writer alone."""
    at_rates = [recorded_at_rate(node, rate, messages, work_dir / f"rate{rate:g}")
                for rate in tqdm(rates, desc="rates", unit="rate", disable=None)]
    cdr = serialize_message(EngineCycle(cycle=0, imep_bar=6.0))
    writes = 20_000

    def write_alone() -> None:
        with tempfile.TemporaryDirectory() as scratch, BagWriter(pathlib.Path(scratch) / "bag") as bag:
            bag.add_topic(ENGINE_CYCLE_TOPIC, MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
            for k in range(writes):
                bag.write_raw(ENGINE_CYCLE_TOPIC, k, cdr)
                if k % 2000 == 1999:
                    bag.flush()

    return {"at_rates": at_rates, "writer_alone_per_s": writes / best_seconds(write_alone, 3),
            "message_cdr_bytes": len(cdr)}


def kill_once(node, rng: np.random.Generator, work_dir: pathlib.Path, index: int) -> dict:
    """Kill a recording recorder once; what its bag kept."""
    run_dir = work_dir / f"kill{index}"
    run_dir.mkdir()
    received: list[EngineCycle] = []
    subscription = create_subscription(node, EngineCycle, ENGINE_CYCLE_TOPIC, received.append, CYCLE_QOS)
    plant = {"plant": str(DEFAULT_PLANT_DIR), "clock": "lockstep", "deadline_s": 0.02, "n_cycles": 100_000,
             "min_subscribers": 2}
    with ros_run("h2df_plant", "plant_node", plant, run_dir):
        with ros_run("h2df_bringup", "recorder_node", {"run_dir": str(run_dir)}, run_dir) as recorder:
            assert spin_until(node, lambda: bool(received), 60.0), "no cycle arrived"
            spin_until(node, lambda: False, rng.uniform(2.0, 4.0))
            killed_ns = time.time_ns()
            recorder.send_signal(signal.SIGKILL)
            received_before = received[-1].cycle
            recorder.wait()
    node.destroy_subscription(subscription)
    bag = run_dir / "bag"
    try:
        cycles = [m for _, _, m in read_messages(bag, [ENGINE_CYCLE_TOPIC])]
        recovered_bytes = 0
    except ValueError:
        recovered_bytes = recover_bag(bag)
        cycles = [m for _, _, m in read_messages(bag, [ENGINE_CYCLE_TOPIC])]
    last = cycles[-1]
    cycles_lost = received_before - last.cycle
    return {"opened_without_recovery": recovered_bytes == 0, "recovered_bytes": recovered_bytes,
            "cycles_in_bag": len(cycles), "contiguous": [c.cycle for c in cycles] == list(range(len(cycles))),
            "seconds_lost": (killed_ns - ns_from_stamp(last.header.stamp)) / 1e9,
            "cycles_lost": cycles_lost, "cdr_bytes_lost": cycles_lost * len(serialize_message(received[-1]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=5, help="SIGKILLs to measure (default 5)")
    parser.add_argument("--rates", type=float, nargs="+", default=[2000, 5000, 10000],
                        help="publishing rates for the throughput, messages/s (default 2000 5000 10000)")
    parser.add_argument("--messages", type=int, default=10_000, help="messages per rate (default 10,000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill times")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json", help="write the figures here")
    args = parser.parse_args()
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))

    rclpy.init()
    node = rclpy.create_node("bench_recorder")
    rng = np.random.default_rng(args.seed)
    try:
        with tempfile.TemporaryDirectory() as scratch:
            work_dir = pathlib.Path(scratch)
            rate = throughput(node, args.rates, args.messages, work_dir)
            kills = [kill_once(node, rng, work_dir, i)
                     for i in tqdm(range(args.kills), desc="kills", unit="kill", disable=None)]
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    lost = [k["seconds_lost"] for k in kills]
    result = {"throughput": rate, "kills": kills, "seconds_lost_max": max(lost),
              "seconds_lost_mean": float(np.mean(lost)), "goals": GOALS,
              "goals_met": max(lost) <= GOALS["seconds_lost_max"] and all(k["contiguous"] for k in kills),
              "machine": machine()}
    for row in rate["at_rates"]:
        print(f"published {row['published']:,} at {row['published_per_s']:,.0f}/s: recorded {row['recorded']:,}")
    print(f"the bag writer alone: {rate['writer_alone_per_s']:,.0f} messages/s")
    print(f"SIGKILL x{len(kills)}: lost {result['seconds_lost_mean']:.2f} s on average, "
          f"{result['seconds_lost_max']:.2f} s at most; opened without recovery "
          f"{sum(k['opened_without_recovery'] for k in kills)}/{len(kills)}")
    write_result(result, args.json)


if __name__ == "__main__":
    main()
