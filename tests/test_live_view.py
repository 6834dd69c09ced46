"""The live view: `h2df live` serves the running graph to a real Foxglove WebSocket client, which receives every cycle
of a lockstep run; the shipped Foxglove layout is the one h2df_bringup.live_view builds and names only channels and
fields that exist."""

from __future__ import annotations

import json
import re
import signal
import socket
import struct
import subprocess
import time

import pytest
from h2df_bringup.live_view import AGENTS, CYCLE_SCRIPT_TOPIC, LAYOUT_FILE, TURNAROUND_SCRIPT_TOPIC, layout, layout_json
from h2df_bringup.rig.plan import shipped_params_file
from h2df_common import signals
from h2df_common.msgtypes import message_class, message_definition, typestore
from h2df_common.topics import ENGINE_CYCLE_TOPIC, MESSAGE_TYPES, resolved
from websockets.sync.client import connect

from ros_processes import H2DF, ros_run

SUBPROTOCOL = "foxglove.sdk.v1"
"""The Foxglove WebSocket protocol as foxglove-sdk serves it."""
MESSAGE_DATA = 0x01
"""Opcode of a binary message-data frame: opcode (1 byte), subscription id (4), receive time (8), payload."""
CYCLES = 40


def free_tcp_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def connected(port: int):
    """A client connected to the server on ``port``, once it listens."""
    deadline = time.monotonic() + 60.0
    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=5.0)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


@pytest.mark.graph
def test_a_websocket_client_receives_every_cycle_of_a_lockstep_run(plant_dir, tmp_path):
    port = free_tcp_port()
    log = (tmp_path / "live.log").open("w")
    live = subprocess.Popen([H2DF, "live", "--port", str(port)], stdout=log,
                            stderr=subprocess.STDOUT)
    try:
        with connected(port) as client:
            assert json.loads(client.recv(timeout=10.0))["op"] == "serverInfo"
            advertised = json.loads(client.recv(timeout=10.0))
            assert advertised["op"] == "advertise"
            channels = {channel["topic"]: channel for channel in advertised["channels"]}
            assert set(channels) == {resolved(topic) for topic in MESSAGE_TYPES}   # the bag's names
            engine = channels[resolved(ENGINE_CYCLE_TOPIC)]
            assert (engine["schemaName"], engine["schemaEncoding"], engine["encoding"]) == (
                MESSAGE_TYPES[ENGINE_CYCLE_TOPIC], "ros2msg", "cdr")
            assert engine["schema"] == message_definition(MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])   # as in the MCAP file
            client.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": engine["id"]}]}))
            time.sleep(0.5)   # the subscription reaches the server before the first cycle
            cycles = []
            with ros_run("h2df_plant", "plant_node", {"plant": str(plant_dir), "n_cycles": CYCLES,
                                                      "deadline_s": 0.005}, tmp_path) as plant:
                while len(cycles) < CYCLES:
                    frame = client.recv(timeout=60.0)
                    if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                        subscription, _ = struct.unpack_from("<IQ", frame, 1)
                        assert subscription == 7
                        cycles.append(typestore().deserialize_cdr(frame[13:], engine["schemaName"]).cycle)
                assert plant.wait(60.0) == 0
        assert cycles == list(range(CYCLES))
        live.send_signal(signal.SIGINT)
        live.send_signal(signal.SIGINT)
        assert live.wait(30.0) == 0
    finally:
        if live.poll() is None:
            live.kill()
            live.wait()
        log.close()
    text = (tmp_path / "live.log").read_text()
    assert f"serving {len(MESSAGE_TYPES)} topics to Foxglove on ws://127.0.0.1:{port}" in text
    assert "Traceback" not in text


def test_the_shipped_layout_is_the_one_the_code_builds():
    assert (shipped_params_file().parent / LAYOUT_FILE).read_text() == layout_json()


def test_the_layout_plots_only_fields_that_exist():
    """Every series names a field of its topic's message (by the .msg files), or one the user scripts output."""
    text = layout().to_json()
    fields = {resolved(topic): set(message_class(msgtype).__dataclass_fields__)
              for topic, msgtype in MESSAGE_TYPES.items()}
    script = json.loads(text)["userScripts"]["h2df_cycle"]["sourceCode"]
    fields[CYCLE_SCRIPT_TOPIC] = {"cycle", "imep_bar", "imep_ref_bar", *json.loads(
        re.search(r"const CONSTANTS = (\{.*\});", script).group(1))}
    fields[TURNAROUND_SCRIPT_TOPIC] = {"agent", "turnaround_us"}
    paths = re.findall(r'"value":"(/[a-z_/0-9]+)(?:\{[^}]*\})?\.([a-z_0-9]+)"', text)
    assert len(paths) == 1 + 1 + 3 * (len(signals.ACTUATORS) + len(signals.OUTPUTS) - 1) + 1 + 2 + len(AGENTS)
    for topic, field in paths:
        assert field in fields[topic], f"{topic}.{field}"
