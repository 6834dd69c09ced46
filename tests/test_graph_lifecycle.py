"""Every node's life as a ROS user lives it, each a real process started as `ros2 run` would: a clean end on one or
two SIGINTs and on SIGTERM (as a terminal's Ctrl-C under `ros2 launch` delivers them), a parameter it does not have
refused, and no cycle lost at the start when the graph is started by hand in any order, because the source holds
its first cycle until the recorder hears every publisher."""

from __future__ import annotations

import contextlib
import pathlib
import random
import shutil
import signal
import subprocess
import time

import pytest
import rclpy
from h2df_bringup.rig.plan import shipped_params_file
from h2df_common.bag import bag_message_counts, read_messages
from h2df_common.topics import ACTUATION_TOPIC, CANDIDATE_TOPIC, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC
from h2df_training.report import missing_cycles, read_run

from ros_processes import free_udp_port, ros_run, wait_until

pytestmark = pytest.mark.graph

SIGNALS = {
    "SIGINT twice at once": ((signal.SIGINT, 0.0), (signal.SIGINT, 0.0)),
    "SIGINT, SIGINT 50 ms later": ((signal.SIGINT, 0.0), (signal.SIGINT, 0.05)),
    "SIGINT, SIGINT 300 ms later": ((signal.SIGINT, 0.0), (signal.SIGINT, 0.3)),
    "SIGTERM, then SIGINT": ((signal.SIGTERM, 0.0), (signal.SIGINT, 0.02)),
    "SIGTERM": ((signal.SIGTERM, 0.0),),
}
"""Ways a node is stopped: (signal, seconds after the one before) each."""
NODES = {
    # node name -> (package, executable, parameters)
    # held at its start gate for the whole test: more subscribers than the graph has, and no timeout before the end
    "plant": ("h2df_plant", "plant_node", {"n_cycles": 5, "min_subscribers": 99, "start_timeout_s": 600.0}),
    "mabx_bridge": ("h2df_mabx_bridge", "bridge_node", {"local_port": 0, "mabx_port": 9}),
    "virtual_mabx": ("h2df_mabx_bridge", "virtual_mabx", {"port": 0, "cycles": 10}),
    "reference": ("h2df_bringup", "reference_node", {}),
    "agent_ppo": ("h2df_agent", "agent_node", {"agent": "ppo"}),
    "agent_mpc": ("h2df_agent", "mpc_node", {}),
    "selector": ("h2df_agent", "selector_node", {}),
    "live": ("h2df_bringup", "live_node", {"port": 0}),
}
GRAPH_CYCLES = 60


@pytest.fixture
def graph_view():
    """A node of this test that sees which nodes are in the graph."""
    rclpy.init()
    node = rclpy.create_node("test_graph_view")
    yield node
    node.destroy_node()
    rclpy.try_shutdown()


def names_in_graph(node) -> set[str]:
    return set(node.get_node_names())


def stop_with(process, steps) -> None:
    for stop_signal, after_s in steps:
        time.sleep(after_s)
        process.send_signal(stop_signal)


def exit_status(process, timeout_s: float, log) -> int | str:
    """The process's exit status; "still running" if it did not end within ``timeout_s``, after the native stacks
    of its threads were written beside ``log`` (``.gdb``, where gdb is installed: a hang inside rcl or DDS holds
    the GIL, so no Python frame shows where) and its Python stacks to ``log`` (faulthandler, on SIGABRT)."""
    try:
        return process.wait(timeout_s)
    except subprocess.TimeoutExpired:
        if gdb := shutil.which("gdb"):
            native = subprocess.run([gdb, "-p", str(process.pid), "-batch", "-ex", "thread apply all bt"],
                                    capture_output=True, text=True, timeout=60.0)
            log.with_suffix(".gdb").write_text(native.stdout)
        process.send_signal(signal.SIGABRT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(5.0)
        return "still running"


def where_it_ended(log) -> str:
    """The log of a node that did not end cleanly: from its Python stacks on if it hung (without the list of
    extension modules that faulthandler writes last, which would push the stacks out of sight) with its native
    stacks, else its end."""
    text = log.read_text()
    if (start := text.find("Fatal Python error")) < 0:
        return f"--- {log.name}:\n{text[-3000:]}"
    native = log.with_suffix(".gdb")
    return (f"--- {log.name}:\n" + text[start:].split("\nExtension modules:")[0]
            + (f"\n--- {native.name}:\n{native.read_text()}" if native.exists() else ""))


def clean_end(log) -> None:
    """The log of a node that ended cleanly: no traceback, no KeyboardInterrupt."""
    text = log.read_text()
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text


def every_node(tmp_path) -> dict:
    """:data:`NODES` and the recorder (its run directory ``tmp_path/run``)."""
    return {**NODES, "recorder": ("h2df_bringup", "recorder_node", {"run_dir": str(tmp_path / "run")})}


def start_nodes(stack: contextlib.ExitStack, nodes: dict, log_dir, extra: dict | None = None) -> dict:
    """Each of ``nodes`` (name -> (package, executable, parameters)) started at once as `ros2 run` would, with
    ``extra`` parameters on each, its log in ``log_dir``, stopped when ``stack`` closes; name -> its process."""
    return {name: stack.enter_context(ros_run(package, executable, {**parameters, **(extra or {})}, log_dir,
                                              node_name=name))
            for name, (package, executable, parameters) in nodes.items()}


@pytest.mark.parametrize("way", SIGNALS)
def test_each_node_ends_cleanly_however_it_is_stopped(way, graph_view, tmp_path):
    with contextlib.ExitStack() as stack:
        processes = start_nodes(stack, NODES, tmp_path)
        assert wait_until(lambda: set(NODES) <= names_in_graph(graph_view), 120.0), names_in_graph(graph_view)
        for process in processes.values():
            stop_with(process, SIGNALS[way])
        statuses = {name: exit_status(process, 30.0, tmp_path / f"{name}.log") for name, process in processes.items()}
    assert statuses == dict.fromkeys(NODES, 0), f"{statuses}\n" + "\n".join(
        where_it_ended(tmp_path / f"{name}.log") for name, status in statuses.items() if status != 0)
    for name in NODES:
        clean_end(tmp_path / f"{name}.log")


def importing_rclpy(process) -> bool:
    """Whether rclpy's library is loaded in ``process`` (or it ended): its executable is importing its node's modules,
    which it does after it took the stop signals and goes on doing for a few hundred milliseconds more."""
    try:
        return "_rclpy_pybind11" in pathlib.Path(f"/proc/{process.pid}/maps").read_text()
    except FileNotFoundError:
        return True


@pytest.mark.parametrize("way", ["SIGINT", "SIGTERM"])
def test_a_node_stopped_while_it_still_imports_its_modules_ends_quietly(way, tmp_path):
    nodes = every_node(tmp_path)
    with contextlib.ExitStack() as stack:
        processes = start_nodes(stack, nodes, tmp_path)
        for process in processes.values():
            assert wait_until(lambda: importing_rclpy(process), 60.0)
            process.send_signal(getattr(signal, way))   # as a launch stopped as soon as it started
        statuses = {name: exit_status(process, 30.0, tmp_path / f"{name}.log") for name, process in processes.items()}
    assert statuses == dict.fromkeys(nodes, 0), statuses
    for name in nodes:
        clean_end(tmp_path / f"{name}.log")


@pytest.mark.parametrize("way", ["SIGINT twice at once", "SIGINT, SIGINT 50 ms later", "SIGTERM, then SIGINT"])
def test_the_recorder_stopped_twice_closes_a_complete_bag(way, plant_dir, tmp_path):
    with ros_run("h2df_bringup", "recorder_node", {"run_dir": str(tmp_path)}, tmp_path) as recorder:
        with ros_run("h2df_plant", "plant_node", {"plant": str(plant_dir), "n_cycles": 400, "clock": "lockstep",
                                                  "deadline_s": 0.005, "wait_for_recorder": True}, tmp_path) as plant:
            assert plant.wait(120.0) == 0, (tmp_path / "plant_node.log").read_text()
        stop_with(recorder, SIGNALS[way])   # at once: it still has messages on their way, and a bag to close
        assert recorder.wait(30.0) == 0
    clean_end(tmp_path / "recorder_node.log")
    assert bag_message_counts(tmp_path / "bag", [ENGINE_CYCLE_TOPIC]) == {ENGINE_CYCLE_TOPIC: 400}
    assert read_run(tmp_path / "bag").cycle.tolist() == list(range(400))   # closed: rosbags reads it whole


def test_a_node_refuses_a_parameter_it_does_not_have_naming_its_own_before_it_makes_or_logs_anything(tmp_path):
    nodes = every_node(tmp_path)
    with contextlib.ExitStack() as stack:
        processes = start_nodes(stack, nodes, tmp_path, {"no_such_parameter": 1})
        statuses = {name: exit_status(process, 60.0, tmp_path / f"{name}.log") for name, process in processes.items()}
    assert statuses == dict.fromkeys(nodes, 2), statuses
    for name in nodes:
        # the error is all it said: no start line, no warning of a file it opened, a socket it bound, a server it ran
        lines = (tmp_path / f"{name}.log").read_text().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {name} has no parameter no_such_parameter; its "
                                                       "parameters: "), f"{name}: {lines}"
    assert ", clock, " in (tmp_path / "plant.log").read_text()   # the parameters it has, to find the one meant
    assert not (tmp_path / "run" / "bag").exists()


GRAPH = {
    # node name -> (package, executable, parameters this test sets after the shipped rig.yaml)
    "recorder": ("h2df_bringup", "recorder_node", {}),
    "agent_ppo": ("h2df_agent", "agent_node", {}),
    "agent_td3": ("h2df_agent", "agent_node", {}),
    "selector": ("h2df_agent", "selector_node", {}),
    "reference": ("h2df_bringup", "reference_node", {}),
    "plant": ("h2df_plant", "plant_node", {"n_cycles": GRAPH_CYCLES, "min_subscribers": 4}),
}
"""The graph by hand, as `ros2 run PACKAGE EXECUTABLE --ros-args -r __node:=NAME --params-file rig.yaml` would
start it: the plant waits for the four nodes that answer its cycles and, as the shipped YAML says, for the recorder
to hear every publisher."""


@pytest.mark.parametrize("order", [
    ["plant", "reference", "selector", "agent_td3", "agent_ppo", "recorder"],   # the source first, the recorder last
    random.Random(15).sample(list(GRAPH), len(GRAPH)),
])
def test_a_graph_started_by_hand_in_any_order_loses_no_cycle_of_any_topic(order, graph_view, tmp_path):
    with contextlib.ExitStack() as stack:
        processes = {}
        for name in order:
            package, executable, parameters = GRAPH[name]
            if name == "recorder":
                parameters = {"run_dir": str(tmp_path)}
            processes[name] = stack.enter_context(ros_run(package, executable, parameters, tmp_path,
                                                          params_file=shipped_params_file(), node_name=name))
            # each one up (or, the plant, maybe done already) before the next starts: the order is the one given
            up = lambda: name in names_in_graph(graph_view) or processes[name].poll() is not None  # noqa: E731
            assert wait_until(up, 60.0), name
        assert processes["plant"].wait(180.0) == 0, (tmp_path / "plant.log").read_text()
        time.sleep(1.0)   # the answer to the last cycle
    run = read_run(tmp_path / "bag")
    assert run.cycle.tolist() == list(range(GRAPH_CYCLES))
    assert missing_cycles(run) == {} and run.missing_inputs == {}
    answers = set(range(1, GRAPH_CYCLES))   # the request, the decision and each agent's candidate for every cycle
    assert answers <= set(run.answer_cycles[REFERENCE_TOPIC]) and answers <= set(run.answer_cycles[ACTUATION_TOPIC])
    candidates = {(m.agent, m.cycle) for _, _, m in read_messages(tmp_path / "bag", [CANDIDATE_TOPIC])}
    assert {(agent, k) for agent in ("ppo", "td3") for k in answers} <= candidates


def test_the_start_gate_names_what_it_waits_for_when_it_gives_up(tmp_path):
    with ros_run("h2df_mabx_bridge", "bridge_node", {"local_port": free_udp_port(), "wait_for_recorder": True,
                                                     "min_subscribers": 0, "start_timeout_s": 2.0}, tmp_path) as bridge:
        assert bridge.wait(60.0) == 1
    text = (tmp_path / "bridge_node.log").read_text()
    assert "mabx_bridge: no first cycle after 2.0 s of waiting for a recorder on /diagnostics" in text
    assert "no recorder status yet" in text and "Traceback" not in text
