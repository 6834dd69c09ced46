"""The node graph end to end: every node a real process, started by the runner (`h2df rig run`, h2df_bringup.rig).

Lockstep runs of a few hundred cycles, each shared by the tests that read it
(module-scoped fixtures): the cascade and the fallback alone on the GRU plant,
the cascade through the bridge and the virtual MABX over UDP, the cascade's
recorded run replayed, and a run in which one agent's policy turns to NaN and
the other agent is killed. Before them, the runner's plan (pure) and its
refusals; after them, the bag read back with rosbags and with the mcap library.
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np
import pytest
import rclpy
from h2df_agent.reference import LoadCycleNote, read_bag_reference
from h2df_agent.selector import FALLBACK, OPERATING_STATES, SelectorConfig
from h2df_agent.selector_node import DIAGNOSTIC_NAME as SELECTOR_STATUS
from h2df_mabx_bridge.bridge_node import DIAGNOSTIC_NAME as LINK_STATUS
from h2df_mabx_bridge.virtual_mabx import DIAGNOSTIC_NAME as VIRTUAL_MABX_STATUS
from h2df_bringup.processes import ros_args
from h2df_bringup.rig.plan import (START_ORDER, RigConfig, Role, parse_overrides, plan_graph, read_params_file,
                                   shipped_params_file)
from h2df_bringup.rig.record import make_run_dir, write_parameters
from h2df_bringup.rig.run import CONFIG_FILE, RigRun
from h2df_msgs.msg import EngineCycle, LoadReference
from h2df_common import signals
from h2df_common.bag import BagWriter, read_messages
from h2df_common.msgtypes import message_class
from h2df_common.diagnostics import values_of
from h2df_common.graph import CYCLE_QOS
from h2df_common.topics import (ACTUATION_TOPIC, CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, MESSAGE_TYPES,
                               REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC, resolved)
from h2df_training import cli
from h2df_training.report import report_run
from h2df_training.validation import ValidationConfig
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from ros_processes import ros_run, wait_until

CYCLES = 300
"""Cycles of each run: enough for several steps and ramps of the generated reference."""
FAULT_FROM_CYCLE = 100
"""In the fault run, ppo's candidates are NaN from this cycle on."""
KILL_AT_CYCLE = 200
"""In the fault run, td3 crashes (SIGKILL) instead of publishing its candidate for this cycle."""
AGENTS = SelectorConfig().agents
"""The default graph's agents."""
FAULT_AGENTS = ("ppo", "td3")
"""The fault run's agents: ppo turns NaN, td3 is killed, then the fallback drives."""

BagEngineCycle = message_class(MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
BagLoadReference = message_class(MESSAGE_TYPES[REFERENCE_TOPIC])
"""The rosbags classes, for writing test bags (h2df_msgs.msg has the rclpy ones)."""


def rig_run(run_dir: pathlib.Path, *options: str) -> dict:
    """``h2df rig run --cycles CYCLES --out run_dir OPTIONS``; the metrics it reported."""
    status = cli.main(["rig", "run", "--cycles", str(CYCLES), "--out", str(run_dir), *options])
    assert status == 0, f"h2df rig run exited with {status}; logs in {run_dir / 'logs'}"
    return json.loads((run_dir / "metrics.json").read_text())


def messages(run_dir: pathlib.Path, topic: str) -> list:
    """Every message of ``topic`` in the run's bag, in log-time order."""
    return [m for _, _, m in read_messages(run_dir / "bag", [topic])]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> pathlib.Path:
    return tmp_path_factory.mktemp("rig")


@pytest.fixture(scope="module")
def cascade(runs):
    """The cascade of PPO and TD3 on the GRU plant: (run dir, metrics)."""
    return runs / "cascade", rig_run(runs / "cascade", "--plant", "gru")


@pytest.fixture(scope="module")
def fallback(runs):
    """The fallback map alone (forced) on the GRU plant with the same reference."""
    return runs / "fallback", rig_run(runs / "fallback", "--plant", "gru", "--force", FALLBACK)


@pytest.fixture(scope="module")
def virtual_mabx(runs):
    """The cascade through the MABX bridge and the virtual MABX over UDP."""
    return runs / "virtual_mabx", rig_run(runs / "virtual_mabx", "--plant", "mabx")


@pytest.fixture(scope="module")
def replay(runs, cascade):
    """The cascade's bag replayed (its engine cycles and its reference)."""
    return runs / "replay", rig_run(runs / "replay", "--plant", "replay", "--bag", str(cascade[0] / "bag"))


@pytest.fixture(scope="module")
def faults(runs):
    """ppo's policy emits NaN from FAULT_FROM_CYCLE; td3 crashes at KILL_AT_CYCLE (its own ``fault:=crash``: the
    cycle is the graph's, where a kill by this runner would come as many cycles late as its view lags the loop):
    (run dir, metrics). Two agents, so that the fallback drives once both are out."""
    run_dir = runs / "faults"
    config = RigConfig(plant="gru", cycles=CYCLES, agents=FAULT_AGENTS, overrides=(
        "agent_ppo.fault=nan", f"agent_ppo.fault_start_cycle={FAULT_FROM_CYCLE}",
        "agent_td3.fault=crash", f"agent_td3.fault_start_cycle={KILL_AT_CYCLE}"))
    with RigRun(plan_graph(config, run_dir)) as run:
        run.wait(progress=False)
    assert list(run.deaths) == ["agent_td3"]
    return run_dir, report_run(run_dir)


# The plan: which nodes, in which order, with what; refused before anything starts.

@pytest.mark.parametrize("plant, options, source_nodes", [
    ("gru", {}, ["plant"]),
    ("replay", {"replay_bag": "BAG"}, ["plant"]),
    ("mabx", {}, ["virtual_mabx", "mabx_bridge"]),   # the virtual MABX waits for the bridge's first heartbeat
    ("mabx", {"mabx_address": "192.168.140.2", "reference": "bench"}, ["mabx_bridge"]),
])
def test_plan_starts_recorder_first_and_source_last(plant, options, source_nodes, tmp_path):
    if plant == "replay":
        options["replay_bag"] = str(write_bag(tmp_path / "bag", references={k: 6.0 for k in range(5)}))
    plan = plan_graph(RigConfig(plant=plant, **options), tmp_path / "run")
    names = [[node.name for node in stage] for stage in plan.stages]
    loop = [f"agent_{agent}" for agent in AGENTS] + ["selector"] + (
        [] if options.get("reference") == "bench" else ["reference"])
    assert names == [["recorder"], loop, *([name] for name in source_nodes)]
    assert plan.source == source_nodes[0]


def test_remote_agents_are_cascaded_but_not_started(tmp_path):
    plan = plan_graph(RigConfig(agents=("ppo", "td3"), remote_agents=("ppo",)), tmp_path / "run")
    assert [node.name for node in plan.stages[1]] == ["agent_td3", "selector", "reference"]
    (selector,) = [node for node in plan.nodes if node.name == "selector"]
    assert selector.parameters["agents"] == ["ppo", "td3"]


def test_shipped_yaml_is_the_validation_reference_and_names_only_graph_nodes(tmp_path):
    sections = read_params_file(shipped_params_file())
    validation = ValidationConfig()
    assert sections["reference"]["seed"] == validation.reference_seed
    assert sections["reference"]["n_cycles"] == validation.n_cycles
    every_node = {node.name for plant in ("gru", "mabx")
                  for node in plan_graph(RigConfig(plant=plant, agents=(*AGENTS, "mpc")), tmp_path).nodes}
    assert set(sections) <= every_node
    assert plan_graph(RigConfig(), tmp_path).cycles == validation.n_cycles


@pytest.mark.parametrize("config, message", [
    (RigConfig(plant="hil"), "plant 'hil'"),
    (RigConfig(force="mpc"), "force one of the agents"),
    (RigConfig(agents=()), "at least one agent"),
    (RigConfig(remote_agents=("sac",)), "remote agents"),
    (RigConfig(reference="bench"), "needs --plant mabx"),
    (RigConfig(plant="mabx", reference="bench"), "virtual_mabx.load_request_bar"),
    (RigConfig(reference="no/such/file.csv"), "neither"),
    (RigConfig(plant="replay"), "--bag"),
    (RigConfig(plant="replay", replay_bag="/no/such"), "--bag /no/such: no rosbag2 bag there"),
    (RigConfig(namespace="rig1"), "absolute ROS namespace"),
    (RigConfig(overrides=("planet.mode=gru",)), "no node 'planet'"),
    (RigConfig(overrides=("selector.deadline_s",)), "NODE.PARAM=VALUE"),
])
def test_plan_refuses_what_cannot_run(config, message, tmp_path):
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        plan_graph(config, tmp_path / "run")


def test_a_load_cycle_beyond_the_trained_loads_is_planned_with_a_note(tmp_path):
    beyond = tmp_path / "beyond.csv"
    beyond.write_text("imep_ref_bar\n" + "5.0\n" * 12 + "9.6\n" * 4)
    with pytest.warns(LoadCycleNote, match=r"5\.00 to 9\.60 bar, 0% of its cycles below and 25% above the 3 to 9"):
        plan = plan_graph(RigConfig(reference=str(beyond)), tmp_path / "run")
    assert plan.cycles == 16


def test_plan_gives_each_node_its_role_and_orders_by_role(tmp_path):
    plan = plan_graph(RigConfig(plant="mabx", agents=("ppo", "mpc")), tmp_path / "run")
    assert {node.name: node.role for node in plan.nodes} == {
        "recorder": Role.RECORDER, "agent_ppo": Role.AGENT, "agent_mpc": Role.AGENT, "selector": Role.SELECTOR,
        "reference": Role.REFERENCE, "mabx_bridge": Role.SOURCE, "virtual_mabx": Role.MABX}
    stage = {role: k for k, roles in enumerate(START_ORDER) for role in roles}
    assert [stage[node.role] for node in plan.nodes] == sorted(stage[node.role] for node in plan.nodes)
    assert plan.source == "virtual_mabx" and plan.names(Role.AGENT) == ("agent_ppo", "agent_mpc")


def test_overrides_are_yaml_1_2_values():
    assert parse_overrides(("selector.deadline_s=0.05", "agent_ppo.fault=nan", "selector.agents=[ppo]",
                            "selector.margin=1e-1", "plant.deadline_s=1")) == {
        "selector": {"deadline_s": 0.05, "agents": ["ppo"], "margin": 0.1}, "agent_ppo": {"fault": "nan"},
        "plant": {"deadline_s": 1}}


def test_an_int_set_for_a_double_parameter_reaches_the_node_as_a_double(tmp_path):
    """The YAML's and the run's own values say the type: ``--set selector.deadline_s=1`` is 1.0 (rcl would read
    ``-p deadline_s:=1`` as an integer, which the node's double parameter refuses); an int parameter stays int."""
    plan = plan_graph(RigConfig(overrides=("selector.deadline_s=1", "plant.seed=3", "plant.n_cycles=7")), tmp_path)
    selector, plant = (next(n for n in plan.nodes if n.name == name) for name in ("selector", "plant"))
    assert selector.parameters["deadline_s"] == 1.0 and isinstance(selector.parameters["deadline_s"], float)
    assert "deadline_s:=1.0" in ros_args(selector.parameters)
    assert (plant.parameters["seed"], plant.parameters["n_cycles"]) == (3, 7)
    assert all(isinstance(plant.parameters[name], int) for name in ("seed", "n_cycles"))


def test_a_launchs_parameter_file_gives_each_node_its_values_with_their_types(tmp_path):
    """rig.launch.py hands the nodes ``RUN_DIR/parameters.yaml``: rcl reads each value back as the plan holds it, a
    string that reads as a number included (launch_ros's own file of a dict wrote ``fault: nan`` unquoted, rcl read
    a double, and the agent refused it and exited)."""
    overrides = ("agent_ppo.fault=nan", "selector.deadline_s=0.03", "selector.force=''", "plant.seed=3")
    plan = plan_graph(RigConfig(agents=("ppo", "td3"), overrides=overrides), tmp_path / "run")
    make_run_dir(plan.run_dir)
    path = write_parameters(plan, {launch.name: launch.parameters for launch in plan.nodes})
    assert path.parent == plan.run_dir
    rclpy.init(args=["--ros-args", "--params-file", str(path)])
    try:
        for launch in plan.nodes:
            node = rclpy.create_node(launch.name, automatically_declare_parameters_from_overrides=True)
            read = {name: node.get_parameter(name).value for name in launch.parameters}
            given = {name: list(value) if isinstance(value, tuple) else value
                     for name, value in launch.parameters.items()}
            assert read == given and [type(v) for v in read.values()] == [type(v) for v in given.values()], launch.name
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
    agent = next(launch for launch in plan.nodes if launch.name == "agent_ppo")
    assert agent.parameters["fault"] == "nan"


def test_params_file_numbers_are_yaml_1_2(tmp_path):
    params = tmp_path / "rig.yaml"
    params.write_text("virtual_mabx:\n  ros__parameters:\n    deadline_s: 5e-1\n    load_request_bar: 0e0\n")
    assert read_params_file(params) == {"virtual_mabx": {"deadline_s": 0.5, "load_request_bar": 0.0}}
    with pytest.raises(ValueError, match="--reference bench with the virtual MABX needs its request"):
        plan_graph(RigConfig(plant="mabx", reference="bench", params_file=str(params)), tmp_path / "run")


def write_bag(path: pathlib.Path, references: dict[int, float] | None = None,
              bench_requests: dict[int, float] | None = None) -> pathlib.Path:
    """A bag with LoadReference messages for ``references`` and engine cycles 0..N carrying ``bench_requests``."""
    header = message_class("std_msgs/msg/Header")(stamp=message_class("builtin_interfaces/msg/Time")(sec=0, nanosec=0),
                                                  frame_id="")
    bench_requests = bench_requests or {}
    with BagWriter(path) as writer:
        writer.add_topic(ENGINE_CYCLE_TOPIC, MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
        writer.add_topic(REFERENCE_TOPIC, MESSAGE_TYPES[REFERENCE_TOPIC])
        for k in range(max([*bench_requests, *(references or {}), 0]) + 1):
            request = bench_requests.get(k, math.nan)
            writer.write(ENGINE_CYCLE_TOPIC, k, BagEngineCycle(
                header=header, cycle=k, source=EngineCycle.SOURCE_MABX, imep_bar=6.0, nox_ppm=100.0, soot_mg_m3=0.1,
                mprr_bar_per_deg=2.0, **dict(zip(signals.ACTUATOR_FIELDS, signals.BASE_CALIBRATION.tolist())),
                engine_speed_rpm=1500.0, h2_energy_share_pct=math.nan, ca50_deg=math.nan,
                load_request_valid=not math.isnan(request), load_request_imep_bar=request, status_flags=0,
                safety_stop_flags=0))
        for k, value in (references or {}).items():
            writer.write(REFERENCE_TOPIC, k, BagLoadReference(header=header, cycle=k, origin=LoadReference.ORIGIN_CSV,
                                                              imep_ref_bar=value))
    return path


@pytest.mark.parametrize("references, bench_requests, expected", [
    ({2: 5.0, 3: 6.0, 5: 7.0}, {}, [5.0, 5.0, 5.0, 6.0, 6.0, 7.0]),   # before the first: the first; gaps: held
    (None, {0: 5.5, 1: 6.5}, [5.5, 5.5, 6.5]),                        # the request sent with k is for k+1
    ({1: 5.0}, {0: 9.0}, [5.0, 5.0]),                                 # the reference stream wins
])
def test_bag_reference_by_cycle(references, bench_requests, expected, tmp_path):
    bag = write_bag(tmp_path / "bag", references, bench_requests)
    np.testing.assert_array_equal(read_bag_reference(bag), expected)


@pytest.mark.parametrize("references, message", [
    (None, "no LoadReference"),
    ({1: math.nan}, "cycle 1 is nan bar"),
])
def test_bag_reference_refuses_a_bag_without_valid_requests(references, message, tmp_path):
    with pytest.raises(ValueError, match=message):
        read_bag_reference(write_bag(tmp_path / "bag", references))


@pytest.mark.graph
def test_reference_node_with_a_lead_sends_each_request_once_ahead(tmp_path):
    """lead_cycles:=2: engine cycle k brings the request for k+2; a jump or a restart of the counter starts again."""
    rclpy.init()
    node = rclpy.create_node("test_reference_lead")
    received: list[int] = []
    node.create_subscription(LoadReference, REFERENCE_TOPIC, lambda m: received.append(m.cycle), CYCLE_QOS)
    cycles = node.create_publisher(EngineCycle, ENGINE_CYCLE_TOPIC, CYCLE_QOS)
    spin = lambda: rclpy.spin_once(node, timeout_sec=0.05)  # noqa: E731
    try:
        with ros_run("h2df_bringup", "reference_node", {"lead_cycles": 2}, log_dir=tmp_path):
            assert wait_until(lambda: cycles.publish(EngineCycle(cycle=0)) or received, 30.0, spin)
            assert wait_until(lambda: len(received) >= 2, 5.0, spin)
            del received[:]   # the probes' answer: the first cycle brings k+1 and k+2, its repeats nothing
            for k in (1, 2, 3, 3, 10, 11, 0):
                cycles.publish(EngineCycle(cycle=k))
            assert wait_until(lambda: len(received) >= 8, 10.0, spin)
            for _ in range(10):
                spin()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    assert received == [3, 4, 5,     # one each, two ahead; the repeated 3 brings nothing
                        11, 12, 13,  # the jump to 10: again from 11
                        1, 2]        # the counter back at 0: again from 1


# The runner's refusals once nodes run: the failing node named, its log kept, nothing left running.

@pytest.mark.graph
@pytest.mark.parametrize("setting, message", [
    ("recorder.flush_period=0.5", "recorder has no parameter flush_period"),
    ("reference.source=wave", "reference exited with status 2 while starting"),
])
def test_run_stops_at_a_bad_node_and_names_it(setting, message, tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert cli.main(["rig", "run", "--cycles", "10", "--out", str(run_dir), "--set", setting]) == 2
    error = capsys.readouterr().err
    assert message in error
    node = setting.split(".")[0]
    assert (run_dir / "logs" / f"{node}.log").is_file()
    config = json.loads((run_dir / CONFIG_FILE).read_text())
    assert "plant" not in config["nodes"]   # the source never started
    assert all(node["exit_status"] is not None for node in config["nodes"].values())


@pytest.mark.graph
def test_yaml_numbers_reach_the_nodes_from_the_params_file_and_from_set(tmp_path):
    """1e-4 style numbers are doubles in the params file (read by rcl in each node) and in ``--set`` (read by the
    runner), and an int given for a double parameter is taken: as the nodes report their parameters."""
    params = tmp_path / "rig.yaml"
    params.write_text(shipped_params_file().read_text().replace("flush_period_s: 0.5", "flush_period_s: 25e-2"))
    run_dir = tmp_path / "run"
    assert cli.main(["rig", "run", "--cycles", "10", "--out", str(run_dir), "--params-file", str(params),
                     "--set", "selector.deadline_s=1", "--set", "plant.deadline_s=3e-1"]) == 0
    reported = {name: node["parameters"] for name, node in json.loads((run_dir / CONFIG_FILE).read_text())["nodes"]
                .items()}
    assert reported["recorder"]["flush_period_s"] == 0.25
    assert reported["selector"]["deadline_s"] == 1.0 and reported["plant"]["deadline_s"] == 0.3
    assert [m.cycle for m in messages(run_dir, ENGINE_CYCLE_TOPIC)] == list(range(10))


# The closed loop.

@pytest.mark.graph
@pytest.mark.parametrize("run", ["cascade", "fallback", "virtual_mabx", "replay", "faults"])
def test_every_cycle_is_in_the_bag_and_answered(run, request):
    run_dir, metrics = request.getfixturevalue(run)[:2]
    cycles = [m.cycle for m in messages(run_dir, ENGINE_CYCLE_TOPIC)]
    assert cycles == list(range(CYCLES)), "engine cycles missing, repeated or out of order"
    assert metrics["missing_cycles"] == 0 and metrics["engine_cycles"] == CYCLES
    for topic in (ACTUATION_TOPIC, SELECTOR_STATUS_TOPIC):
        answers = sorted(m.answers_cycle for m in messages(run_dir, topic))
        unanswered = sorted(set(cycles) - set(answers))
        assert answers == cycles, f"{topic}: no answer to engine cycles {unanswered[:10]}, {len(answers)} answers"
    assert metrics["cycles_above_any_hard_limit"] == 0
    config = json.loads((run_dir / CONFIG_FILE).read_text())
    assert config["nodes"]["selector"]["parameters"]["agents"] == list(FAULT_AGENTS if run == "faults" else AGENTS)
    assert all(node["exit_status"] == 0 for name, node in config["nodes"].items() if name != "agent_td3")


@pytest.mark.graph
@pytest.mark.parametrize("run", ["cascade", "virtual_mabx", "faults"])
def test_every_selector_status_explains_the_choice(run, request):
    run_dir = request.getfixturevalue(run)[0]
    statuses = messages(run_dir, SELECTOR_STATUS_TOPIC)
    agents = sorted(FAULT_AGENTS if run == "faults" else AGENTS)
    for status in statuses:
        assert status.reason and status.operating_state in OPERATING_STATES
        assert sorted(status.candidates) == agents and len(status.rejections) == len(status.candidates)
        assert status.chosen in (*status.candidates, FALLBACK, "hold")
        if status.chosen in status.candidates:   # an agent's candidate is applied only if it passed
            assert status.rejections[list(status.candidates).index(status.chosen)] == ""
    assert {s.chosen for s in statuses} & set(agents), "no agent ever drove"


@pytest.fixture(scope="module")
def virtual_fallback(runs):
    """The fallback map alone (forced) through the MABX bridge and the virtual MABX."""
    return runs / "virtual_fallback", rig_run(runs / "virtual_fallback", "--plant", "mabx", "--force", FALLBACK)


@pytest.mark.graph
def test_cascade_tracks_better_than_the_fallback_alone_on_an_engine_the_map_was_not_fitted_to(virtual_mabx,
                                                                                             virtual_fallback):
    """The map is the GRU plant's steady-state inverse, open loop: on the GRU it is nearly exact in steady state,
    on the virtual engine only the agents' feedback removes its error."""
    assert virtual_mabx[1]["imep_rmse_bar"] < virtual_fallback[1]["imep_rmse_bar"]
    assert set(virtual_fallback[1]["sources"]) == {FALLBACK}
    assert set(virtual_mabx[1]["sources"]) <= {*AGENTS, FALLBACK}


@pytest.mark.graph
def test_commands_reach_the_virtual_mabx_over_udp(virtual_mabx):
    run_dir, metrics = virtual_mabx
    cycles = {m.cycle: m for m in messages(run_dir, ENGINE_CYCLE_TOPIC)}
    assert {m.source for m in cycles.values()} == {EngineCycle.SOURCE_MABX}
    commands = {m.cycle: m for m in messages(run_dir, ACTUATION_TOPIC)}
    for k in range(1, CYCLES):   # the engine applied the selector's command in every cycle after the first
        assert cycles[k].status_flags & EngineCycle.STATUS_RL_ACTIVE, f"cycle {k} ran the base calibration"
        np.testing.assert_allclose([getattr(cycles[k], f) for f in signals.ACTUATOR_FIELDS],
                                   [getattr(commands[k], f) for f in signals.ACTUATOR_FIELDS], rtol=1e-6)
    assert metrics["plant_fallback_cycles"] == 0


@pytest.mark.graph
def test_the_bag_ends_with_every_nodes_final_counters(virtual_mabx):
    """Each node publishes its status once more as it stops, whenever its once-a-second status came last."""
    run_dir, _ = virtual_mabx
    last = {array.status[0].name: values_of(array) for array in messages(run_dir, DIAGNOSTICS_TOPIC)}
    decisions = messages(run_dir, SELECTOR_STATUS_TOPIC)
    assert int(last[SELECTOR_STATUS]["last_cycle"]) == max(status.cycle for status in decisions)
    assert int(last[VIRTUAL_MABX_STATUS]["cycles"]) == CYCLES
    assert int(last[VIRTUAL_MABX_STATUS]["commands_applied"]) == CYCLES - 1   # every cycle after the first
    assert int(last[LINK_STATUS]["accepted"]) == CYCLES
    assert int(last[LINK_STATUS]["commands_sent"]) == CYCLES   # its last cycle answered too, then it stops


@pytest.mark.graph
def test_replay_plays_the_recorded_cycles_and_reference(cascade, replay):
    recorded, replayed = (messages(run[0], ENGINE_CYCLE_TOPIC) for run in (cascade, replay))
    for field in signals.OUTPUT_FIELDS + signals.ACTUATOR_FIELDS:
        assert [getattr(m, field) for m in replayed] == [getattr(m, field) for m in recorded]
    assert {m.source for m in replayed} == {EngineCycle.SOURCE_REPLAY}
    references = {m.cycle: m for m in messages(replay[0], REFERENCE_TOPIC)}
    recorded_references = {m.cycle: m.imep_ref_bar for m in messages(cascade[0], REFERENCE_TOPIC)}
    assert {k: m.imep_ref_bar for k, m in references.items()} == recorded_references
    assert {m.origin for m in references.values()} == {LoadReference.ORIGIN_BAG}


@pytest.mark.graph
def test_nan_policy_and_crashed_agent_leave_the_loop_within_one_cycle(faults):
    run_dir, metrics = faults
    statuses = {s.cycle: s for s in messages(run_dir, SELECTOR_STATUS_TOPIC)}
    assert statuses[FAULT_FROM_CYCLE - 1].chosen in ("ppo", "td3")
    assert all(s.chosen != "ppo" for k, s in statuses.items() if k >= FAULT_FROM_CYCLE), \
        "ppo drove with a NaN candidate"
    assert any("finite" in s.rejections[list(s.candidates).index("ppo")] for s in statuses.values())
    # td3's last candidate: in the bag, or on record in a decision only (one lost between the dying agent and the
    # recorder: the selector got it, the recorder did not)
    offered = [k for k, s in statuses.items() if s.offered[list(s.candidates).index("td3")]]
    last_td3 = max([c.cycle for c in messages(run_dir, CANDIDATE_TOPIC) if c.agent == "td3"] + offered)
    assert last_td3 == KILL_AT_CYCLE - 1   # every candidate up to its crash
    for k in range(last_td3 + 1, CYCLES + 1):   # from the first cycle without td3 on: the fallback, every cycle
        assert k in statuses, f"no decision for cycle {k}"
        assert statuses[k].chosen == FALLBACK, f"cycle {k}: {statuses[k].chosen} ({statuses[k].reason})"
    assert metrics["plant_fallback_cycles"] == 0, "the plant held its actuation: no decision came within its deadline"
    chosen = statuses[last_td3]
    if chosen.chosen == "td3":   # the last candidate td3 drove with is on record in the decision itself
        assert chosen.chosen_answers_cycle == last_td3 - 1 and math.isfinite(chosen.chosen_doi_main_ms)
    for command in messages(run_dir, ACTUATION_TOPIC):   # nothing non-finite or out of bounds reached the plant
        u = np.array([getattr(command, f) for f in signals.ACTUATOR_FIELDS])
        assert np.all(np.isfinite(u))
        assert np.all(u >= signals.ACTUATOR_LOWER) and np.all(u <= signals.ACTUATOR_UPPER)
    nan_candidates = [c for c in messages(run_dir, CANDIDATE_TOPIC) if c.agent == "ppo" and c.cycle >= FAULT_FROM_CYCLE]
    assert nan_candidates and all(math.isnan(c.doi_main_ms) for c in nan_candidates)
    assert metrics["sources"]["td3"]["cycles"] > 0 and metrics["sources"][FALLBACK]["cycles"] > 0


@pytest.mark.graph
def test_bag_reads_back_with_rosbags_and_mcap(cascade):
    bag = cascade[0] / "bag"
    by_rosbags: dict[str, list] = {}
    for topic, _, message in read_messages(bag):
        by_rosbags.setdefault(topic, []).append(message)
    (mcap_file,) = bag.glob("*.mcap")
    by_mcap: dict[str, list] = {}
    with mcap_file.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, message in reader.iter_decoded_messages():
            by_mcap.setdefault(channel.topic, []).append(message)
    assert set(by_rosbags) == set(by_mcap) == {resolved(topic) for topic in MESSAGE_TYPES}
    assert {t: len(m) for t, m in by_rosbags.items()} == {t: len(m) for t, m in by_mcap.items()}
    for a, b in zip(by_rosbags[resolved(ENGINE_CYCLE_TOPIC)], by_mcap[resolved(ENGINE_CYCLE_TOPIC)]):
        assert (a.cycle, a.imep_bar, a.doi_h2_ms) == (b.cycle, b.imep_bar, b.doi_h2_ms)
