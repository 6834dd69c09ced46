"""The limit of the lockstep graph: a bare rclpy relay with the graph's topology and nothing else.

The processes as the graph has them, each a node that only relays: a source
publishing one engine cycle of 16 floats and waiting for its answer, the
agents (as many as the graph's cascade has, three; one with ``--agents 1``) answering each cycle with a candidate,
a selector waiting for the cycle and every candidate and answering the
source, and a recorder subscribed to all three topics. Reliable QoS, depth
50, as the graph's cycle topics (``h2df_common.graph.CYCLE_QOS``), the recorder's queues 1,000 deep as the graph's
recorder has them (``h2df_bringup.recorder_node.RECORDER_QOS``: it is not part of the lockstep and may fall behind),
each endpoint made as the graph's are
(``h2df_common.graph.create_publisher``: without rclpy's default event handlers), each node on the graph's
executor spun as ``run_node`` spins the graph's (``h2df_common.graph.prepare_to_spin``, then ``spin_once()``).
The source sends its first cycle once the recorder has heard every publisher of its topics for
``START_SETTLE_S``, as the graph's start gate holds it (without that, 2 of 60 quick relays lost the first 155 and
145 timed answers of the selector: its publisher and the recorder had not found each other yet). Each relay runs its
cycles after 50 warm-up cycles and reports the cycles per second between its first and last timed cycle, and
whether the recorder heard every cycle on every topic.

What runs, with the graph's agents and with one: ``h2df``, the executor the
graph's nodes spin (``h2df_common.executor.LeanExecutor``), rclpy's
``SingleThreadedExecutor`` (``single``) and ``rclpy.experimental.EventsExecutor``
(``events``); ``--executor multi`` adds ``MultiThreadedExecutor``, which relays so slowly
here (28 cycles/s with two agents, 200 cycles) that it is left out
of the default. The graph's own lockstep figures (bench_graph.py) are read as a
ratio to the relay with the same executor, measured in the same run (``make
bench`` prints both).

    python bench/bench_relay.py [--quick] [--executor NAME ...] [--agents N ...] [--json OUT.json]

``--quick`` relays 200 cycles with the graph's executor and agents
(the test suite runs it: that the relay completes, not how fast).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass

from h2df_agent.selector import SelectorConfig
from h2df_common.dds import loopback_environment

from timing import machine, write_result

EXECUTORS = ("h2df", "single", "multi", "events")
"""The graph's executor and those rclpy offers, by the name this script gives them."""
WARMUP_CYCLES = 50
"""Cycles relayed before the clock starts (discovery settles, caches warm)."""
RESEND_S = 0.5
"""A warm-up cycle not answered within this is sent again (a candidate published before its reader matched)."""
STALL_S = 5.0
"""A timed cycle not answered within this ends the relay as stalled (a message lost for good): the figure says so."""
CYCLE_FLOATS = 16
"""Floats of the engine cycle, as h2df_msgs/EngineCycle carries them."""
GRAPH_EXECUTOR = "h2df"
"""The executor the graph's nodes spin (h2df_common.graph.run_node): the relay its figures are a ratio to."""
WAKE_TIMER_EXECUTORS = ("h2df", "single")
"""The executors that wait without a timeout, woken by ``prepare_to_spin``'s timer, as ``run_node`` spins."""
GOAL_GRAPH_OVER_RELAY = 0.8
"""The goal: the lockstep graph on the GRU plant at least this fraction of the relay with its executor."""
GOAL_MABX_OVER_GRAPH = 0.8
"""The goal: the lockstep graph through the bridge and the virtual MABX at least this fraction of the GRU-plant
graph's rate."""
STOP = -1.0
"""The index that ends the relay: each node passes it on and ends."""
TOPICS = ("cycle", "candidate", "actuation")
READY_TOPIC = "recorder_ready"
"""The recorder's word to the source that it hears every publisher (as the graph's recorder says so on /diagnostics)."""
GRAPH_AGENTS = len(SelectorConfig().agents)
"""The agents of the graph's cascade (the selector's default): the relay the graph is a ratio to has as many."""


@dataclass(frozen=True)
class RelayConfig:
    """What to relay."""

    cycles: int = 3000
    """Timed cycles of each relay."""
    executors: tuple[str, ...] = ("h2df", "single", "events")
    """The executors to measure (of :data:`EXECUTORS`)."""
    agent_counts: tuple[int, ...] = (GRAPH_AGENTS, 1)
    """How many agents answer each cycle, one relay each."""


QUICK = RelayConfig(cycles=200, executors=(GRAPH_EXECUTOR,), agent_counts=(GRAPH_AGENTS,))
"""``--quick``'s sizes."""


def make_executor(name: str):
    """A new executor of the kind ``name`` (one of :data:`EXECUTORS`)."""
    from h2df_common.executor import LeanExecutor
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor
    return {"h2df": LeanExecutor, "single": SingleThreadedExecutor, "multi": MultiThreadedExecutor,
            "events": EventsExecutor}[name]()


def run_role(role: str, agents: int, cycles: int, executor_name: str, index: int, out: pathlib.Path) -> None:
    """Run one node of the relay until the stop index passed through it; the source and the recorder write what
    they measured as JSON to ``out``."""
    import rclpy
    from h2df_bringup.recorder_node import RECORDER_QOS
    from h2df_common.graph import (ACK_TIMEOUT_S, START_CHECK_S, START_SETTLE_S, WAKE_S, create_publisher,
                                   create_subscription, prepare_to_spin, wait_for_acks)
    from h2df_common.graph import CYCLE_QOS as qos   # the graph's cycle topics' QoS
    from std_msgs.msg import Float64MultiArray

    rclpy.init()
    node = rclpy.create_node(f"relay_{role}{index}")
    done = rclpy.task.Future()

    def message(values: list[float]) -> Float64MultiArray:
        return Float64MultiArray(data=values)

    if role == "source":
        publisher = create_publisher(node, Float64MultiArray, "cycle", qos)
        state = {"next": 0, "sent_s": 0.0, "start_s": None, "resent": 0, "started": False, "stalled_at": None,
                 "recorder_ready": False}
        total = WARMUP_CYCLES + cycles

        def send(cycle: float) -> None:
            state["sent_s"] = time.perf_counter()
            publisher.publish(message([cycle] + [0.5] * (CYCLE_FLOATS - 1)))

        def on_actuation(msg: Float64MultiArray) -> None:
            cycle = msg.data[0]
            if cycle == STOP:
                done.set_result(True)
                return
            if cycle != state["next"]:
                return   # an answer to a warm-up cycle sent twice
            state["next"] += 1
            if state["next"] == WARMUP_CYCLES:
                state["start_s"] = time.perf_counter()
            if state["next"] == total:
                state["seconds"] = time.perf_counter() - state["start_s"]
                send(STOP)
            else:
                send(float(state["next"]))

        def on_timer() -> None:
            listening = publisher.get_subscription_count() >= agents + 2   # agents, selector, recorder
            if (not state["started"] and listening and node.count_publishers("actuation") >= 1
                    and state["recorder_ready"]):
                state["started"] = True
                send(0.0)
            elif (state["started"] and state["next"] < WARMUP_CYCLES
                  and time.perf_counter() - state["sent_s"] > RESEND_S):
                state["resent"] += 1
                send(float(state["next"]))
            elif (state["next"] > WARMUP_CYCLES and state["stalled_at"] is None and "seconds" not in state
                  and time.perf_counter() - state["sent_s"] > STALL_S):
                state["stalled_at"] = state["next"]
                state["seconds"] = state["sent_s"] - state["start_s"]
                send(STOP)

        def on_recorder_ready(_msg: Float64MultiArray) -> None:
            state["recorder_ready"] = True

        create_subscription(node, Float64MultiArray, "actuation", on_actuation, qos)
        create_subscription(node, Float64MultiArray, READY_TOPIC, on_recorder_ready, qos)
        node.create_timer(0.05, on_timer)
    elif role == "agent":
        publisher = create_publisher(node, Float64MultiArray, "candidate", qos)

        def on_cycle(msg: Float64MultiArray) -> None:
            publisher.publish(message([msg.data[0], float(index), 0.1, 0.2, 0.3, 0.4]))
            if msg.data[0] == STOP:
                done.set_result(True)

        create_subscription(node, Float64MultiArray, "cycle", on_cycle, qos)
    elif role == "selector":
        publisher = create_publisher(node, Float64MultiArray, "actuation", qos)
        heard: dict[float, set[float]] = {}   # cycle -> who was heard of it: the source (-1) and each agent

        def on_input(msg: Float64MultiArray, sender: float | None = None) -> None:
            cycle = msg.data[0]
            who = heard.setdefault(cycle, set())
            who.add(msg.data[1] if sender is None else sender)
            if len(who) == agents + 1:
                del heard[cycle]
                publisher.publish(message([cycle, 0.1, 0.2, 0.3, 0.4]))
                if cycle == STOP:
                    done.set_result(True)

        create_subscription(node, Float64MultiArray, "cycle", lambda msg: on_input(msg, -1.0), qos)
        create_subscription(node, Float64MultiArray, "candidate", on_input, qos)
    else:   # recorder
        seen = {topic: set() for topic in TOPICS}
        stops: set[str] = set()
        ready = create_publisher(node, Float64MultiArray, READY_TOPIC, qos)
        heard_all_since: list[float] = []   # when its subscriptions last came to hear every publisher

        def on_start_check() -> None:   # until the first cycle came: ready once it heard everyone for a while
            publishers = {topic: subscriptions[topic].get_publisher_count() for topic in TOPICS}
            if publishers != {"cycle": 1, "candidate": agents, "actuation": 1}:
                heard_all_since.clear()
            elif not heard_all_since:
                heard_all_since.append(time.monotonic())
            elif time.monotonic() - heard_all_since[0] >= START_SETTLE_S:
                ready.publish(message([1.0]))

        def recorder_callback(topic: str):
            def on_message(msg: Float64MultiArray) -> None:
                start_check.cancel()
                if msg.data[0] == STOP:
                    stops.add(topic)
                    if len(stops) == len(TOPICS):
                        done.set_result(True)
                elif msg.data[0] >= WARMUP_CYCLES:
                    seen[topic].add(msg.data[0])
            return on_message

        subscriptions = {topic: create_subscription(node, Float64MultiArray, topic, recorder_callback(topic),
                                                    RECORDER_QOS) for topic in TOPICS}
        start_check = node.create_timer(START_CHECK_S, on_start_check)

    # The graph's executor and rclpy's single-threaded one spin as h2df_common.graph.run_node spins. The others wait
    # with spin_once's timeout: on the wake-up timer of prepare_to_spin every process of an EventsExecutor relay
    # waited for good (and its spin_until_future_complete never returns in this rclpy).
    timeout_s = None if executor_name in WAKE_TIMER_EXECUTORS else WAKE_S
    if timeout_s is None:
        prepare_to_spin(node)
    executor = make_executor(executor_name)
    executor.add_node(node)
    while not done.done():
        executor.spin_once(timeout_sec=timeout_s)
    if role == "source":
        out.write_text(json.dumps({key: state[key] for key in ("seconds", "resent", "stalled_at")}))
    elif role == "recorder":
        out.write_text(json.dumps({topic: len(seen[topic]) for topic in TOPICS}))
    wait_for_acks(node, ACK_TIMEOUT_S)   # the stop index reached whom it was for; then exit as the graph's nodes do
    executor.shutdown()                  # (h2df_common.graph.run_node): without DDS teardown, which can deadlock
    os._exit(0)                          # (eProsima/Fast-DDS#6502; it hung an agent of the quick relay once)


def relay(executor: str, agents: int, cycles: int, folder: pathlib.Path) -> dict:
    """Run one relay of ``cycles`` with ``agents`` agents, every node on ``executor``: its cycles per second and
    whether every cycle was recorded on every topic."""
    roles = [("recorder", 0), ("selector", 0), *(("agent", i) for i in range(agents)), ("source", 0)]
    environment = os.environ | loopback_environment() | {"ROS_DOMAIN_ID": os.environ.get("ROS_DOMAIN_ID", "77")}
    load = os.getloadavg()[0]
    processes = []
    for role, index in roles:
        out = folder / f"{executor}_{agents}_{role}{index}.json"
        command = [sys.executable, __file__, "--role", role, "--index", str(index), "--agents", str(agents),
                   "--cycles", str(cycles), "--executor", executor, "--role-out", str(out)]
        processes.append((role, index, out, subprocess.Popen(command, env=environment)))
    deadline_s = time.monotonic() + 60.0 + cycles / 50.0
    try:
        for role, index, _, process in processes:
            try:
                status = process.wait(max(0.1, deadline_s - time.monotonic()))
            except subprocess.TimeoutExpired:   # a node that never saw the stop: the relay hung
                hung = [f"{r}{i}" for r, i, _, p in processes if p.poll() is None]
                return {"load_average_1min": load, "cycles": cycles, "cycles_per_s": math.nan,
                        "hung": hung, "every_cycle_recorded": False}
            if status != 0:
                raise RuntimeError(f"relay {executor}/{agents}: the {role} exited with {status}")
    finally:
        for *_, process in processes:
            if process.poll() is None:
                process.kill()
                process.wait()
    source = json.loads((folder / f"{executor}_{agents}_source0.json").read_text())
    recorded = json.loads((folder / f"{executor}_{agents}_recorder0.json").read_text())
    # cycles heard per topic (the candidate topic: one message per agent and cycle, counted once per cycle)
    complete = all(recorded[topic] == cycles for topic in TOPICS)
    relayed = cycles if source["stalled_at"] is None else source["stalled_at"] - WARMUP_CYCLES
    return {"load_average_1min": load, "cycles": cycles, "seconds": round(source["seconds"], 3),
            "cycles_per_s": round((relayed - 1) / source["seconds"], 1), "warmup_resent": source["resent"],
            "stalled_at_cycle": source["stalled_at"], "every_cycle_recorded": complete,
            "recorded": {topic: recorded[topic] for topic in TOPICS}}


def measure(config: RelayConfig) -> dict:
    """Every relay of ``config``: executor -> agents -> its figures."""
    with tempfile.TemporaryDirectory(prefix="bench_relay_") as folder:
        relays = {executor: {str(agents): relay(executor, agents, config.cycles, pathlib.Path(folder))
                             for agents in config.agent_counts}
                  for executor in config.executors}
    return {"config": asdict(config), "machine": machine(), "relay": relays}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="200 cycles, the graph's executor and agents")
    parser.add_argument("--executor", nargs="+", choices=EXECUTORS, default=None, help="executors to measure")
    parser.add_argument("--agents", nargs="+", type=int, default=None, help="agent counts to measure")
    parser.add_argument("--cycles", type=int, default=None, help="timed cycles of each relay")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json", help="write the results here")
    parser.add_argument("--role", choices=("source", "agent", "selector", "recorder"), help=argparse.SUPPRESS)
    parser.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--role-out", type=pathlib.Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role:
        run_role(args.role, args.agents[0], args.cycles, args.executor[0], args.index, args.role_out)
        return
    config = QUICK if args.quick else RelayConfig()
    config = RelayConfig(cycles=args.cycles or config.cycles, executors=tuple(args.executor or config.executors),
                         agent_counts=tuple(args.agents or config.agent_counts))
    result = measure(config)
    print(json.dumps(result["relay"], indent=2))
    write_result(result, args.json)


if __name__ == "__main__":
    main()
