"""The agent node as a process (started as `ros2 run h2df_agent agent_node` would): two agents beside the lockstep GRU
plant and the reference node answer every engine cycle k with a candidate for k+1, a non-finite input publishes
nothing and says so on /diagnostics, and bad parameters or artifacts exit 2 saying what to do. The NMPC node
(`mpc_node`, the agent node with the NMPC) does the same in the lockstep loop."""

from __future__ import annotations

import math
import shutil
from collections import defaultdict

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from h2df_agent.agent_core import shipped_policy
from h2df_msgs.msg import Actuation, EngineCycle, LoadReference, PolicyAction
from h2df_common import signals
from h2df_common.graph import (ACTUATION_TOPIC, CANDIDATE_TOPIC, CYCLE_QOS, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC,
                              REFERENCE_TOPIC)
from h2df_common.stamps import ns_from_stamp

from ros_processes import ros_run, wait_until

pytestmark = pytest.mark.graph

CYCLES = 60
FAULT_START = 20
MPC_CYCLES = 40


def run_agent(agent: str, log_dir, **parameters):
    """The agent node named ``agent_<agent>``, as the graph runner starts it; its log in ``log_dir``."""
    return ros_run("h2df_agent", "agent_node", {"agent": agent, **parameters}, log_dir, node_name=f"agent_{agent}")


class Rig:
    """The test's end of the graph: records candidates, engine cycles and agent diagnostics.

    With ``agents`` it plays the selector: once each of them offered a
    candidate for a cycle, the first one's goes to the plant as the
    ``Actuation`` for that cycle.
    """

    def __init__(self, agents: tuple[str, ...] = ()):
        rclpy.init()
        self.node = rclpy.create_node("test_agent_rig")
        self.agents = agents
        self.candidates: dict[str, list[PolicyAction]] = defaultdict(list)
        self.cycles: list[EngineCycle] = []
        self.diagnostics: dict[str, list[DiagnosticStatus]] = defaultdict(list)
        self.actuation = self.node.create_publisher(Actuation, ACTUATION_TOPIC, CYCLE_QOS)
        self.engine_cycle = self.node.create_publisher(EngineCycle, ENGINE_CYCLE_TOPIC, CYCLE_QOS)
        self.reference = self.node.create_publisher(LoadReference, REFERENCE_TOPIC, CYCLE_QOS)
        self.node.create_subscription(PolicyAction, CANDIDATE_TOPIC, self._on_candidate, CYCLE_QOS)
        self.node.create_subscription(EngineCycle, ENGINE_CYCLE_TOPIC, self.cycles.append, CYCLE_QOS)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, 10)

    def _on_candidate(self, candidate: PolicyAction) -> None:
        self.candidates[candidate.agent].append(candidate)
        offered = [next((c for c in self.candidates[a] if c.cycle == candidate.cycle), None) for a in self.agents]
        if self.agents and None not in offered:
            chosen = offered[0]
            message = Actuation(cycle=chosen.cycle, answers_cycle=chosen.answers_cycle,
                                source=Actuation.SOURCE_AGENT, agent=chosen.agent)
            for name in signals.ACTUATOR_FIELDS:
                setattr(message, name, getattr(chosen, name))
            self.actuation.publish(message)

    def _on_diagnostics(self, array: DiagnosticArray) -> None:
        for status in array.status:
            self.diagnostics[status.name].append(status)

    def spin(self) -> None:
        rclpy.spin_once(self.node, timeout_sec=0.05)

    def close(self) -> None:
        self.node.destroy_node()
        rclpy.try_shutdown()


def actuation(message: PolicyAction | EngineCycle) -> np.ndarray:
    """The four actuator fields of a candidate or an engine cycle, in signal order."""
    return np.array([getattr(message, f) for f in signals.ACTUATOR_FIELDS])


def counters(status: DiagnosticStatus) -> dict[str, str]:
    return {v.key: v.value for v in status.values}


@pytest.fixture
def rig():
    rig = Rig(agents=("ppo", "td3"))
    yield rig
    rig.close()


def test_agents_beside_the_lockstep_plant_answer_each_cycle_with_the_next(rig, plant_dir, tmp_path):
    plant = {"mode": "gru", "plant": str(plant_dir), "clock": "lockstep", "deadline_s": 1.0, "n_cycles": CYCLES,
             "min_subscribers": 4}   # reference, two agents, this test
    with (ros_run("h2df_bringup", "reference_node", {"seed": 7}, tmp_path),
          run_agent("ppo", tmp_path),
          run_agent("td3", tmp_path, fault="nan", fault_start_cycle=FAULT_START)):
        # the plant waits for its own subscribers only: let the agents find the reference node first
        assert wait_until(lambda: rig.node.count_subscribers(REFERENCE_TOPIC) == 2
                          and rig.node.count_publishers(REFERENCE_TOPIC) == 2   # the reference node's and the rig's
                          and rig.node.count_publishers(CANDIDATE_TOPIC) == 2, 20.0, rig.spin)
        with ros_run("h2df_plant", "plant_node", plant, tmp_path) as plant_process:
            assert wait_until(lambda: plant_process.poll() is not None, 60.0, rig.spin), \
                (tmp_path / "plant_node.log").read_text()
        named = ("h2df_agent: agent_ppo", "h2df_agent: agent_td3")
        assert wait_until(lambda: all(any(counters(s)["last_cycle"] == str(CYCLES - 1) for s in rig.diagnostics[n])
                                      for n in named), 5.0, rig.spin)
    assert plant_process.returncode == 0
    assert [c.cycle for c in rig.cycles] == list(range(CYCLES))

    ppo, td3 = rig.candidates["ppo"], rig.candidates["td3"]
    # every cycle answered (the first one may fall before the agents heard the reference node)
    assert [c.cycle for c in ppo] == list(range(ppo[0].cycle, CYCLES + 1)) and ppo[0].cycle <= 2
    assert [c.cycle for c in td3] == list(range(td3[0].cycle, CYCLES + 1)) and td3[0].cycle <= 2
    for candidate in ppo + td3:
        assert candidate.answers_cycle == candidate.cycle - 1
        turnaround_us = (ns_from_stamp(candidate.header.stamp) - ns_from_stamp(candidate.received_stamp)) / 1e3
        assert 0.0 < candidate.compute_time_us <= turnaround_us
    for candidate in ppo + [c for c in td3 if c.cycle < FAULT_START]:
        u = actuation(candidate)
        assert np.all((signals.ACTUATOR_LOWER <= u) & (u <= signals.ACTUATOR_UPPER))
    assert all(np.isnan(actuation(c)).all() for c in td3 if c.cycle >= FAULT_START)
    for candidate in ppo[:-1]:   # the plant ran PPO's candidates
        np.testing.assert_array_equal(actuation(rig.cycles[candidate.cycle]), actuation(candidate))

    assert rig.diagnostics["h2df_agent: agent_ppo"][-1].level == DiagnosticStatus.OK
    assert rig.diagnostics["h2df_agent: agent_td3"][-1].level == DiagnosticStatus.WARN   # fault injection is on
    assert counters(rig.diagnostics["h2df_agent: agent_ppo"][-1])["non_finite_inputs"] == "0"


def publish_cycle(rig: Rig, k: int, imep_bar: float) -> None:
    """Engine cycle k (near the base calibration) and the load request for k+1, as plant and reference would."""
    cycle = EngineCycle(cycle=k, source=EngineCycle.SOURCE_GRU_PLANT, imep_bar=imep_bar, nox_ppm=600.0,
                        soot_mg_m3=0.5, mprr_bar_per_deg=4.0, engine_speed_rpm=signals.ENGINE_SPEED_RPM)
    for name, value in zip(signals.ACTUATOR_FIELDS, signals.BASE_CALIBRATION):
        setattr(cycle, name, float(value))
    rig.engine_cycle.publish(cycle)
    rig.reference.publish(LoadReference(cycle=k + 1, origin=LoadReference.ORIGIN_GENERATED, imep_ref_bar=6.5))


def test_a_non_finite_engine_cycle_publishes_nothing_and_warns_on_diagnostics(tmp_path):
    rig = Rig()
    try:
        with run_agent("ppo", tmp_path):
            assert wait_until(lambda: rig.engine_cycle.get_subscription_count() == 2   # the agent's and the rig's
                              and rig.reference.get_subscription_count() == 1
                              and rig.node.count_publishers(CANDIDATE_TOPIC) == 1, 20.0, rig.spin)
            for k in range(8):
                publish_cycle(rig, k, math.nan if k == 4 else 6.0 + 0.01 * k)
                if k == 4:
                    assert wait_until(lambda: any(s.level == DiagnosticStatus.WARN
                                                  for s in rig.diagnostics["h2df_agent: agent_ppo"]), 10.0, rig.spin)
                else:
                    assert wait_until(lambda: len(rig.candidates["ppo"]) == k + (k < 4), 10.0, rig.spin)
            assert wait_until(lambda: counters(rig.diagnostics["h2df_agent: agent_ppo"][-1])["candidates"] == "7",
                              5.0, rig.spin)
    finally:
        rig.close()
    assert [c.cycle for c in rig.candidates["ppo"]] == [1, 2, 3, 4, 6, 7, 8]
    warning = next(s for s in rig.diagnostics["h2df_agent: agent_ppo"] if s.level == DiagnosticStatus.WARN)
    assert "dropped engine cycle 4: not finite" in warning.message
    last = counters(rig.diagnostics["h2df_agent: agent_ppo"][-1])
    assert last["non_finite_inputs"] == "1" and last["resyncs"] == "2"


def run_to_exit(parameters: dict, log_dir, executable: str = "agent_node") -> tuple[int, str]:
    """Run an agent node (or another h2df_agent ``executable``) with ``parameters`` until it exits; status and log."""
    with ros_run("h2df_agent", executable, parameters, log_dir) as process:
        assert wait_until(lambda: process.poll() is not None, 30.0)
    return process.returncode, (log_dir / f"{executable}.log").read_text()


@pytest.mark.parametrize("parameters, message", [
    ({"agent": "sac"}, "no shipped policy named 'sac' (shipped: ppo, ppo_h2, td3); use one of those names or give"),
    ({"agent": "agent-1"}, "use letters, digits and _"),
    ({"fault": "sometimes"}, "fault='sometimes'; use one of nan, inf, late, crash"),
    ({"fault": "late"}, "fault:=late needs fault_delay_s:=<seconds> above 0"),
    ({"fault": "late", "fault_delay_s": 1}, "give fault_delay_s as a float, with a decimal point: fault_delay_s:=1.0"),
    ({"fault_start_cycle": -1}, "parameter fault_start_cycle=-1 must be >= 0"),
])
def test_bad_parameters_exit_2_saying_what_to_do(parameters, message, tmp_path):
    status, log = run_to_exit(parameters, tmp_path)
    assert status == 2 and message in log


def test_a_damaged_policy_exits_2_saying_what_to_do(tmp_path):
    policy = shutil.copytree(shipped_policy("ppo"), tmp_path / "policy")
    (policy / "spec.json").write_text('{"format": "h2df-policy", ')
    status, log = run_to_exit({"policy": str(policy)}, tmp_path)
    assert status == 2 and "spec.json: not valid JSON" in log and "re-export the policy with `h2df agent train`" in log


def test_the_nmpc_node_beside_the_lockstep_plant_answers_each_cycle_with_the_next(plant_dir, tmp_path):
    rig = Rig(agents=("mpc",))   # the rig applies the NMPC's candidates
    plant = {"mode": "gru", "plant": str(plant_dir), "clock": "lockstep", "deadline_s": 1.0, "n_cycles": MPC_CYCLES,
             "min_subscribers": 3}   # reference, the NMPC, this test
    try:
        with (ros_run("h2df_bringup", "reference_node", {"seed": 7}, tmp_path),
              ros_run("h2df_agent", "mpc_node", {}, tmp_path, node_name="agent_mpc")):
            assert wait_until(lambda: rig.node.count_subscribers(REFERENCE_TOPIC) == 1
                              and rig.node.count_publishers(REFERENCE_TOPIC) == 2
                              and rig.node.count_publishers(CANDIDATE_TOPIC) == 1, 20.0, rig.spin)
            with ros_run("h2df_plant", "plant_node", plant, tmp_path) as plant_process:
                assert wait_until(lambda: plant_process.poll() is not None, 60.0, rig.spin), \
                    (tmp_path / "plant_node.log").read_text()
            assert wait_until(lambda: any(counters(s)["last_cycle"] == str(MPC_CYCLES - 1)
                                          for s in rig.diagnostics["h2df_agent: agent_mpc"]), 5.0, rig.spin)
    finally:
        rig.close()
    assert plant_process.returncode == 0

    mpc = rig.candidates["mpc"]
    assert [c.cycle for c in mpc] == list(range(mpc[0].cycle, MPC_CYCLES + 1)) and mpc[0].cycle <= 2
    for candidate in mpc:
        assert candidate.answers_cycle == candidate.cycle - 1
        turnaround_us = (ns_from_stamp(candidate.header.stamp) - ns_from_stamp(candidate.received_stamp)) / 1e3
        assert 0.0 < candidate.compute_time_us <= turnaround_us
        u = actuation(candidate)
        assert np.all(np.isfinite(u)) and np.all((signals.ACTUATOR_LOWER <= u) & (u <= signals.ACTUATOR_UPPER))
    for candidate in mpc[:-1]:   # the plant ran them
        np.testing.assert_array_equal(actuation(rig.cycles[candidate.cycle]), actuation(candidate))
    last = rig.diagnostics["h2df_agent: agent_mpc"][-1]
    assert last.level == DiagnosticStatus.OK and counters(last)["solver"] == "sqp (qpoases)"
    assert "qpOASES" not in (tmp_path / "agent_mpc.log").read_text()   # the solver's banner is kept out of the log


@pytest.mark.parametrize("settings, message", [
    (None, "nmpc_config: {path} does not exist; give a YAML or JSON file of NmpcConfig settings"),
    ("horizn: 3\n", "{path}: unknown setting(s) horizn; known: horizon,"),
    ("horizon: 0\n", "{path}: horizon and max_iterations must be at least 1"),
    ("solver: acados\n", "{path}: solver must be one of sqp, ipopt"),
])
def test_the_nmpc_node_refuses_a_bad_settings_file_with_exit_2(settings, message, tmp_path):
    path = tmp_path / "nmpc.yaml"
    if settings is not None:
        path.write_text(settings)
    status, log = run_to_exit({"nmpc_config": str(path)}, tmp_path, "mpc_node")
    assert status == 2 and message.format(path=path) in log
