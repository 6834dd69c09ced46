"""The selector node as a process, in lockstep with the plant node (GRU) and the reference node: the fallback
drives without agents, candidates from a test-side publisher (NaN ones included) are chosen or rejected with the
reason in every status, `ros2 param set` (the SetParameters service) forces the fallback at run time, and bad
parameters exit with status 2."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from h2df_agent.selector_node import DIAGNOSTIC_NAME as SELECTOR_STATUS
from h2df_msgs.msg import Actuation, EngineCycle, PolicyAction, SelectorStatus
from h2df_common import signals
from h2df_common.graph import (ACTUATION_TOPIC, CANDIDATE_TOPIC, CYCLE_QOS, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC,
                              REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC)
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from ros_processes import ros_run, wait_until

pytestmark = pytest.mark.graph

AgentFunction = Callable[[EngineCycle], np.ndarray]
"""A fake agent: engine cycle k -> its candidate actuation for k+1."""


class Probe:
    """The test's end of the graph: records what the selector publishes and plays fake agents."""

    def __init__(self, agents: dict[str, AgentFunction]):
        rclpy.init()
        self.node = rclpy.create_node("test_selector_probe")
        self.agents = agents
        self.cycles: list[EngineCycle] = []
        self.statuses: list[SelectorStatus] = []
        self.actuations: list[Actuation] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.candidates = self.node.create_publisher(PolicyAction, CANDIDATE_TOPIC, CYCLE_QOS)
        # A queue for a whole run: with the fallback forced the graph runs as fast as it can, faster than
        # this node takes its messages.
        record = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
        self.node.create_subscription(EngineCycle, ENGINE_CYCLE_TOPIC, self._on_cycle, record)
        self.node.create_subscription(SelectorStatus, SELECTOR_STATUS_TOPIC, self.statuses.append, record)
        self.node.create_subscription(Actuation, ACTUATION_TOPIC, self.actuations.append, record)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self.diagnostics.append, record)
        self.parameters = self.node.create_client(SetParameters, "/selector/set_parameters")

    def _on_cycle(self, cycle: EngineCycle) -> None:
        self.cycles.append(cycle)
        for name, act in self.agents.items():
            message = PolicyAction(cycle=cycle.cycle + 1, answers_cycle=cycle.cycle, agent=name)
            for field, value in zip(signals.ACTUATOR_FIELDS, act(cycle)):
                setattr(message, field, float(value))
            self.candidates.publish(message)

    def spin(self) -> None:
        rclpy.spin_once(self.node, timeout_sec=0.02)

    def graph_ready(self) -> bool:
        """Whether the selector and the reference node are up and seen (publishers and subscriptions matched)."""
        count = self.node.count_publishers
        return (count(ACTUATION_TOPIC) >= 1 and count(REFERENCE_TOPIC) >= 1
                and self.candidates.get_subscription_count() >= 1
                and self.node.count_subscribers(ENGINE_CYCLE_TOPIC) >= 3)

    def set_parameter(self, name: str, value):
        """Set a parameter of the selector as `ros2 param set /selector NAME VALUE` does; the service's result."""
        assert self.parameters.wait_for_service(timeout_sec=10.0)
        future = self.parameters.call_async(SetParameters.Request(parameters=[Parameter(name, value=value)
                                                                              .to_parameter_msg()]))
        assert wait_until(future.done, 10.0, self.spin)
        return future.result().results[0]

    def close(self) -> None:
        self.node.destroy_node()
        rclpy.try_shutdown()


def run_graph(selector_parameters: dict, agents: dict[str, AgentFunction], cycles: int, log_dir,
              during: Callable[[Probe], None] = lambda probe: None) -> Probe:
    """Selector and reference node, then the plant (GRU, lockstep) for ``cycles`` cycles; the probe's records.

    ``during`` is called between spins while the plant runs.
    """
    probe = Probe(agents)
    try:
        with (ros_run("h2df_agent", "selector_node", selector_parameters, log_dir),
              ros_run("h2df_bringup", "reference_node", {}, log_dir)):
            assert wait_until(probe.graph_ready, 30.0, probe.spin), (log_dir / "selector_node.log").read_text()
            plant_parameters = {"clock": "lockstep", "deadline_s": 5.0, "n_cycles": cycles, "min_subscribers": 3}
            with ros_run("h2df_plant", "plant_node", plant_parameters, log_dir) as plant:
                assert wait_until(lambda: plant.poll() is not None, 120.0, lambda: (probe.spin(), during(probe))), \
                    (log_dir / "plant_node.log").read_text()
                assert plant.returncode == 0
                # the last decision: its status and its actuation, two topics whose messages come in either order
                wait_until(lambda: len(probe.statuses) >= cycles and len(probe.actuations) >= cycles, 5.0, probe.spin)
    finally:
        probe.close()
    return probe


def assert_contiguous_and_explained(probe: Probe, cycles: int) -> None:
    """One Actuation and one SelectorStatus for every cycle 1..cycles, each with its reason; every cycle applied."""
    assert [s.cycle for s in probe.statuses] == list(range(1, cycles + 1))
    assert [a.cycle for a in probe.actuations] == list(range(1, cycles + 1))
    assert [c.cycle for c in probe.cycles] == list(range(cycles))
    assert all(c.status_flags & EngineCycle.STATUS_RL_ACTIVE for c in probe.cycles[1:])   # no plant deadline missed
    for status, actuation in zip(probe.statuses, probe.actuations):
        assert status.reason and len(status.rejections) == len(status.candidates)
        assert (actuation.source, actuation.shield_flags) == (status.source, status.shield_flags)
        u = np.array([getattr(actuation, f) for f in signals.ACTUATOR_FIELDS])
        assert np.all((u >= signals.ACTUATOR_LOWER) & (u <= signals.ACTUATOR_UPPER))


def leading_holds(statuses: list[SelectorStatus]) -> int:
    """How many decisions at the start held the actuation for want of a load request (DDS still discovering)."""
    holds = 0
    while holds < len(statuses) and statuses[holds].chosen == "hold":
        assert statuses[holds].reason == "no load request yet: hold"
        holds += 1
    return holds


def test_without_agents_the_fallback_drives_every_cycle(tmp_path):
    cycles = 150
    probe = run_graph({"agents": []}, {}, cycles, tmp_path)
    assert_contiguous_and_explained(probe, cycles)
    driven = probe.statuses[leading_holds(probe.statuses):]
    assert len(driven) > cycles - 30
    assert all(s.chosen == "fallback" and s.reason == "no agents configured: fallback" for s in driven)
    assert all(a.source == Actuation.SOURCE_FALLBACK and a.agent == "" for a in probe.actuations[-len(driven):])
    assert all(np.isfinite([s.predicted_imep_bar, s.predicted_nox_ppm]).all() and s.turnaround_us > 0
               for s in driven)
    reports = [d.status[0] for d in probe.diagnostics if d.status and d.status[0].name == SELECTOR_STATUS]
    assert reports and any(v.key == "cycles_fallback" and int(v.value) > 0 for r in reports for v in r.values)


def test_candidates_are_chosen_or_rejected_with_the_reason_and_force_switches_at_run_time(tmp_path):
    def ppo(cycle: EngineCycle) -> np.ndarray:   # NaN every third cycle, else hold the applied actuation
        return np.full(4, np.nan) if cycle.cycle % 3 == 0 else np.array(
            [getattr(cycle, f) for f in signals.ACTUATOR_FIELDS])

    def td3(cycle: EngineCycle) -> np.ndarray:
        return np.array([getattr(cycle, f) for f in signals.ACTUATOR_FIELDS])

    refusals = []

    def force_fallback_midway(probe: Probe) -> None:
        if len(probe.statuses) >= 100 and not refusals:
            refusals.append(probe.set_parameter("force", "mpc"))
            refusals.append(probe.set_parameter("margin", 0.5))
            assert probe.set_parameter("force", "fallback").successful

    cycles = 250
    order = ["ppo", "td3"]
    parameters = {"agents": order, "arbitration": "operating_state", "steady_order": order, "transient_order": order,
                  "near_limit_order": order, "refine": False, "deadline_s": 1.0}   # the candidates as they came
    probe = run_graph(parameters, {"ppo": ppo, "td3": td3}, cycles, tmp_path, force_fallback_midway)
    assert_contiguous_and_explained(probe, cycles)
    assert not refusals[0].successful and "neither a configured agent" in refusals[0].reason
    assert not refusals[1].successful   # read-only: set at start only

    statuses = probe.statuses[leading_holds(probe.statuses):]
    forced = [s for s in statuses if s.shield_flags & Actuation.SHIELD_FORCED]
    cascade = statuses[:len(statuses) - len(forced)]
    assert forced and statuses[-len(forced):] == forced   # once forced, forced until the end
    assert len(cascade) > 50
    for status in cascade:
        assert status.candidates == ["ppo", "td3"] and status.leader == "ppo"
        if status.answers_cycle % 3 == 0:
            assert (status.chosen, status.rejections) == ("td3", ["non-finite", ""])
            assert status.reason == "ppo non-finite; td3 passed"
            assert status.shield_flags & Actuation.SHIELD_NON_FINITE
        else:
            assert (status.chosen, status.reason) == ("ppo", "ppo passed")
    for status in forced:
        assert (status.chosen, status.reason, status.source) == ("fallback", "forced: fallback",
                                                                 Actuation.SOURCE_FALLBACK)


@pytest.mark.parametrize(("parameters", "message"), [
    ({"margin": 1.5}, "parameter margin=1.5 must be in [0.0, 1.0]"),
    ({"margin": 1.0}, "margin must be in [0, 1)"),
    ({"force": "mpc"}, "force='mpc' is neither a configured agent"),
    ({"deadline_s": 0.0}, "parameter deadline_s=0.0 must be in [0.001, 10.0]"),
    ({"agents": ["ppo", "fallback"]}, "may not be called fallback"),
    ({"transient_order": ["tdd3", "ppo"]}, "transient_order names tdd3, which is not among the agents [ppo, td3, ppo_h2]"),
    ({"agents": [], "steady_order": ["ppo"]}, "steady_order names ppo, which is not among the agents []"),
    ({"fallback_map": "/nonexistent/map"}, "no fallback map artifact there"),
    ({"margin": "tight"}, "give margin as a float"),
])
def test_bad_parameters_exit_2_with_the_reason(parameters, message, tmp_path):
    with ros_run("h2df_agent", "selector_node", parameters, tmp_path) as process:
        assert wait_until(lambda: process.poll() is not None, 30.0)
    assert process.returncode == 2
    assert message in (tmp_path / "selector_node.log").read_text()
