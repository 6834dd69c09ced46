"""The agent node: one trained policy answering each engine cycle k with its candidate actuation for cycle k+1.

``ros2 run h2df_agent agent_node --ros-args -r __node:=agent_<agent>`` (the graph runner and the launch files
name it so; several agents run side by side, one process each) with parameters:

- ``agent``: the agent's name (default ``ppo``): it goes into every candidate and the diagnostics name
  ``h2df_agent: agent_<agent>``, and without ``policy`` it picks the shipped policy of that name.
- ``policy``: the policy artifact directory (``h2df agent train`` writes RUN_DIR/policy/); ``""`` takes the
  shipped ``h2df_agent/data/policies/<agent>``.
- ``observer``: the GRU plant artifact the policy was trained on, its state observer; ``""`` takes the one the
  policy names. Either way its hash must be the one in the policy's spec.
- ``fault``, ``fault_delay_s``, ``fault_start_cycle``: the test rig's fault injection for the fault matrix
  (tests/test_fault_matrix.py). From candidate cycle ``fault_start_cycle`` on, ``fault:=nan`` or ``fault:=inf``
  publishes every actuation value as NaN or +infinity, ``fault:=late`` publishes each candidate ``fault_delay_s``
  after it was computed (from a timer: the node goes on taking its input meanwhile), and ``fault:=crash`` ends the
  process with SIGKILL, as a crash would, instead of publishing that cycle's candidate (an agent lost at a cycle of
  the graph's, not at whichever one its runner sees when it kills it). ``""`` (the default): no fault. On the
  command line quote the text (``-p 'fault:="nan"'``): a bare ``nan`` or ``inf`` reads as a number. Never set on a
  real engine: the selector must reject such candidates and go on without a lost agent, which is what the fault
  matrix checks.

It subscribes to ``EngineCycle`` (``/h2df/engine_cycle``) and ``LoadReference`` (``/h2df/reference``) and,
once it has engine cycle k and the request for k+1, publishes a ``PolicyAction`` on ``/h2df/candidates``:
the unshielded actuation for k+1, its compute time (observer, observation and policy), ``received_stamp``
(when engine cycle k arrived) and ``header.stamp`` (when published). Without the request there is no
candidate. Lost, late, repeated, out-of-order and non-finite input are handled by
:class:`h2df_agent.agent_core.AgentCore` (see there); a dropped non-finite input is reported on
``/diagnostics`` at once (WARN), and the counters once a second.

The policy is one controller (:class:`h2df_agent.agent_core.PolicyController`); ``h2df_agent.mpc_node`` runs the
NMPC in the same node by overriding :meth:`AgentNode.make_controller`.

A bad parameter or artifact is reported in one line and the node exits with status 2 before subscribing.
"""

from __future__ import annotations

import math
import os
import re
import signal

import numpy as np
from builtin_interfaces.msg import Time
from h2df_msgs.msg import EngineCycle, LoadReference, PolicyAction
from h2df_common import signals
from h2df_common.diagnostics import OK, WARN, Health
from h2df_common.graph import (CANDIDATE_TOPIC, CYCLE_QOS, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, DiagnosticsPublisher,
                              check_parameters, create_publisher, create_subscription, declare_parameter,
                              run_node)
from h2df_common.stamps import stamp_from_ns
from rclpy.node import Node

from h2df_agent.agent_core import AgentCore, Candidate, Controller, PolicyController, shipped_policy
from h2df_agent.policy import load_policy

FAULT_VALUES = {"nan": math.nan, "inf": math.inf}
"""What ``fault:=nan|inf`` writes into every actuation value of a candidate."""
FAULTS = ("", *FAULT_VALUES, "late", "crash")


class AgentNode(Node):
    """Publishes ``PolicyAction`` on ``/h2df/candidates`` for each engine cycle with its load request.

    A subclass runs another controller: it overrides :meth:`make_controller` (and ``DEFAULT_AGENT``).
    """

    DEFAULT_AGENT = "ppo"
    """The default of parameter ``agent``."""

    def __init__(self) -> None:
        super().__init__("agent")
        self._agent = declare_parameter(self, "agent", self.DEFAULT_AGENT,
                                        "agent name: in each candidate and the diagnostics name agent_<agent>")
        self._fault = declare_parameter(self, "fault", "", "test-rig fault injection: empty (none) | nan | inf | "
                                                           "late | crash")
        self._fault_delay_s = declare_parameter(self, "fault_delay_s", 0.0, "fault:=late: delay before each "
                                                "candidate, s", bounds=(0.0, None))
        self._fault_start_cycle = declare_parameter(self, "fault_start_cycle", 0, "first candidate cycle with the "
                                                    "fault", bounds=(0, None))

        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", self._agent):
            raise ValueError(f"parameter agent={self._agent!r}: use letters, digits and _ (it names the node "
                             "agent_<agent>), e.g. agent:=ppo")
        controller, self._artifact = self.make_controller()
        check_parameters(self)
        if self._fault not in FAULTS:
            raise ValueError(f"parameter fault={self._fault!r}; use one of nan, inf, late, crash, or leave it empty")
        if self._fault == "late" and self._fault_delay_s == 0.0:
            raise ValueError("fault:=late needs fault_delay_s:=<seconds> above 0")
        self._core = AgentCore(controller)
        self._non_finite_reported = 0

        self._publisher = create_publisher(self, PolicyAction, CANDIDATE_TOPIC, CYCLE_QOS)
        self._message = PolicyAction(agent=self._agent)
        """Each candidate's message, filled anew (a publish copies it out; making a new one cost more than filling)."""
        self._diagnostics = DiagnosticsPublisher(self, f"h2df_agent: agent_{self._agent}", self._artifact)
        create_subscription(self, EngineCycle, ENGINE_CYCLE_TOPIC, self._on_engine_cycle, CYCLE_QOS)
        create_subscription(self, LoadReference, REFERENCE_TOPIC, self._on_reference, CYCLE_QOS)
        self.create_timer(1.0, self.publish_status)
        described = ", ".join(f"{key} {value}" for key, value in controller.diagnostics().items())
        self.get_logger().info(
            f"agent {self._agent}: {self._artifact} ({described})"
            f"{f', fault {self._fault} from cycle {self._fault_start_cycle}' if self._fault else ''}")

    def make_controller(self) -> tuple[Controller, str]:
        """Declare the controller's parameters and build it; return it with the artifact it runs.

        The artifact's path is the diagnostics' ``hardware_id``. Here: the
        policy of parameter ``policy`` with its observer. A bad value or
        artifact raises ``ValueError``.
        """
        policy_path = declare_parameter(self, "policy", "", "policy artifact directory; empty: the shipped policy "
                                                            "h2df_agent/data/policies/<agent>")
        observer = declare_parameter(self, "observer", "", "GRU plant artifact the policy was trained on (its state "
                                                           "observer, hash-checked); empty: the one the policy names")
        policy_dir = policy_path or shipped_policy(self._agent)
        return PolicyController(load_policy(policy_dir), observer or None), str(policy_dir)

    def _on_engine_cycle(self, message: EngineCycle) -> None:
        received_ns = self.get_clock().now().nanoseconds
        candidate = self._core.on_engine_cycle(
            message.cycle, [getattr(message, f) for f in signals.OUTPUT_FIELDS],
            [getattr(message, f) for f in signals.ACTUATOR_FIELDS], received_ns)
        self._report_non_finite(f"engine cycle {message.cycle}")
        if candidate is not None:
            self._publish(candidate)

    def _on_reference(self, message: LoadReference) -> None:
        candidate = self._core.on_reference(message.cycle, message.imep_ref_bar)
        self._report_non_finite(f"the load request for cycle {message.cycle}")
        if candidate is not None:
            self._publish(candidate)

    def _publish(self, candidate: Candidate) -> None:
        """Publish ``candidate``, with the fault injected from its cycle on: NaN or infinity in its values, or, for
        ``late``, ``fault_delay_s`` later from a one-shot timer, so that no callback blocks meanwhile; for ``crash``,
        the process ends instead."""
        actuation = candidate.actuation
        if self._fault and candidate.cycle >= self._fault_start_cycle:
            if self._fault == "crash":
                os.kill(os.getpid(), signal.SIGKILL)
            if self._fault == "late":
                self._publish_later(candidate)
                return
            actuation = np.full(len(signals.ACTUATORS), FAULT_VALUES[self._fault])
        self._send(candidate, actuation)

    def _publish_later(self, candidate: Candidate) -> None:
        def fire() -> None:
            self.destroy_timer(timer)
            self._send(candidate, candidate.actuation)

        timer = self.create_timer(self._fault_delay_s, fire)

    def _send(self, candidate: Candidate, actuation: np.ndarray) -> None:
        message = self._message
        message.cycle, message.answers_cycle = candidate.cycle, candidate.answers_cycle
        message.compute_time_us = candidate.compute_time_us
        message.received_stamp = stamp_from_ns(candidate.received_ns, Time)
        for name, value in zip(signals.ACTUATOR_FIELDS, actuation):
            setattr(message, name, float(value))
        message.header.stamp = self.get_clock().now().to_msg()
        self._publisher.publish(message)

    def _report_non_finite(self, what: str) -> None:
        """A WARN on /diagnostics (and the log) if the input just taken was dropped as non-finite."""
        if self._core.counters.non_finite_inputs == self._non_finite_reported:
            return
        self._non_finite_reported = self._core.counters.non_finite_inputs
        text = f"dropped {what}: not finite; no candidate from it, resynchronising at the next good cycle"
        self.get_logger().warning(text, throttle_duration_sec=1.0)
        self.publish_status(WARN, text)

    def publish_status(self, level: int | None = None, text: str | None = None) -> None:
        """The counters and the controller's values; by default OK (WARN while a fault is injected)."""
        if level is None:
            level = WARN if self._fault else OK
            if self._fault:
                text = f"fault injection {self._fault} from cycle {self._fault_start_cycle}"
            elif self._core.last_cycle is None:
                text = "waiting for engine cycles"
            else:
                text = "running"
        values = {**self._core.counters.as_dict(), "last_cycle": self._core.last_cycle,
                  **self._core.controller.diagnostics()}
        self._diagnostics.publish(Health(level, text, values))


def main(args: list[str] | None = None) -> None:
    run_node(AgentNode, args, cycle_critical=True, last_status=AgentNode.publish_status)


if __name__ == "__main__":
    main()
