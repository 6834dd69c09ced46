"""What the live view costs the graph: the selector's turnaround in real time with and without it, and whether the
recorder still records every cycle.

Pairs of real-time graph runs on the GRU plant (``h2df rig run --clock realtime``, one cycle every 0.08 s), one
without the live view and one with it (``--live``) and a Foxglove WebSocket client subscribed to every channel, in
alternating order, so that the machine's load falls on both alike. Each run is reported by ``h2df report``: the
selector's and the agents' turnaround and the loop latency (median, p99), the cycles the bag misses per topic; the
client counts what it received per channel. Goal: the live view adds at most 10 % to the selector's turnaround
p99 (the median over the pairs of the ratio with / without) and the recorder loses no cycle.

    python bench/bench_live.py [--pairs 3] [--cycles 500] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import socket
import statistics
import tempfile
import threading
import time
from collections import Counter

from h2df_bringup.rig.plan import RigConfig, plan_graph
from h2df_bringup.rig.run import RigRun
from h2df_training.report import report_run
from websockets.sync.client import connect

from timing import machine, write_result

GOAL_RATIO = 1.10
"""The selector's turnaround p99 with the live view at most 10 % above the one without."""


class Client(threading.Thread):
    """A Foxglove WebSocket client on ``port`` that subscribes to every channel and counts the messages per topic."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.received: Counter[str] = Counter()
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                with connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"]) as client:
                    self._serve(client)
                return
            except OSError:
                time.sleep(0.1)

    def _serve(self, client) -> None:
        topics: dict[int, str] = {}
        while not self.stop.is_set():
            try:
                frame = client.recv(timeout=0.5)
            except TimeoutError:
                continue
            if isinstance(frame, str) and (message := json.loads(frame))["op"] == "advertise":
                client.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": channel["id"], "channelId": channel["id"]} for channel in message["channels"]]}))
                topics.update({channel["id"]: channel["topic"] for channel in message["channels"]})
            elif isinstance(frame, bytes) and frame[0] == 1:
                self.received[topics[int.from_bytes(frame[1:5], "little")]] += 1


def free_tcp_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def realtime_run(cycles: int, run_dir: pathlib.Path, live: bool) -> dict:
    """One real-time run, with the live view and a client or without; its figures."""
    load = os.getloadavg()[0]
    port = free_tcp_port()
    config = RigConfig(plant="gru", clock="realtime", cycles=cycles, live=live,
                       overrides=(f"live.port={port}",) if live else ())
    client = Client(port)
    if live:
        client.start()
    with RigRun(plan_graph(config, run_dir)) as run:
        run.wait(progress=False)
        client.stop.set()
    metrics = report_run(run_dir)
    latency = metrics["latency"]
    return {"live": live, "load_average_1min": load, "cycles": metrics["engine_cycles"],
            "missing_by_topic": metrics["missing_by_topic"],
            "selector_turnaround_us": latency["selector_turnaround_us"], "loop_latency_us": latency["loop_latency_us"],
            "agent_turnaround_us": {agent: figures["turnaround_us"] for agent, figures in latency["agents"].items()},
            "client_received": dict(client.received), "run_dir": str(run_dir)}


def measure(pairs: int, cycles: int, runs: pathlib.Path) -> dict:
    """``pairs`` pairs of runs, the order alternating; the runs and the ratios of the selector's p99."""
    results = []
    for pair in range(pairs):
        order = (False, True) if pair % 2 == 0 else (True, False)
        done = {live: realtime_run(cycles, runs / f"pair{pair}_{'live' if live else 'plain'}", live)
                for live in order}
        results.append(done)
    ratios = [pair[True]["selector_turnaround_us"]["p99"] / pair[False]["selector_turnaround_us"]["p99"]
              for pair in results]
    return {"config": {"pairs": pairs, "cycles": cycles}, "machine": machine(),
            "runs": [run for pair in results for run in pair.values()],
            "selector_p99_ratio_per_pair": ratios, "selector_p99_ratio_median": statistics.median(ratios),
            "goal_ratio": GOAL_RATIO, "goals_met": {
                "selector_p99_ratio": statistics.median(ratios) <= GOAL_RATIO,
                "no_cycle_lost": all(not run["missing_by_topic"] for pair in results for run in pair.values())}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=3, help="pairs of runs (default: 3)")
    parser.add_argument("--cycles", type=int, default=500, help="cycles of each run (default: 500, 40 s)")
    parser.add_argument("--runs", type=pathlib.Path, default=None, help="folder for the runs (must not exist)")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json", help="write the results here")
    args = parser.parse_args()
    result = measure(args.pairs, args.cycles, args.runs or pathlib.Path(tempfile.mkdtemp(prefix="bench_live_")))
    summary = {k: result[k] for k in ("selector_p99_ratio_per_pair", "selector_p99_ratio_median", "goals_met")}
    summary["runs"] = [{k: run[k] for k in ("live", "load_average_1min", "missing_by_topic", "client_received")}
                       | {"selector_p99_us": run["selector_turnaround_us"]["p99"],
                          "loop_p99_us": run["loop_latency_us"]["p99"]} for run in result["runs"]]
    print(json.dumps(summary, indent=2))
    write_result(result, args.json)


if __name__ == "__main__":
    main()
