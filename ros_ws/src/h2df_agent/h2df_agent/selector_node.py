"""The selector node: the one publisher of ``/h2df/actuation``, the cascade over the agents' candidates with the shield.

``ros2 run h2df_agent selector_node`` (node name ``selector``) with parameters:

- ``agents``: the agents whose candidates it waits for (``[ppo, td3, ppo_h2]``; ``[]``: none, the fallback map drives).
- ``deadline_s``: the longest wait after engine cycle k for the request and the candidates for k+1 (0.04 s,
  half an engine cycle, leaves the other half for the actuation to reach the plant; 0.001 to 10 s).
- ``force``: ``""`` (the cascade decides), an agent's name or ``fallback``; the one parameter settable at run
  time (``ros2 param set /selector force td3``), other values are refused with the reason.
- ``observer``, ``fallback_map``: the GRU plant artifact of the one-step prediction and the fallback map
  (``""``: the shipped ones).
- every other field of :class:`h2df_agent.selector.SelectorConfig` (the margin, the orders, the thresholds), as
  described there; an order naming an agent that is not in ``agents`` is refused.

Engine cycle k (``/h2df/engine_cycle``), its load request (``/h2df/reference``) and the ``PolicyAction``
candidates for k+1 (``/h2df/candidates``) go to :class:`h2df_agent.selector_core.SelectorCore`, which pairs
them and decides as soon as all are in, else at the deadline. Each decision is published as ``Actuation`` on
``/h2df/actuation``, then ``SelectorStatus`` on ``/h2df/selector_status``, with what the decision acted on
(:func:`~h2df_agent.selector_core.inputs_record`) and two latencies (monotonic clock):
``turnaround_us`` from the input that completed the decision (or the deadline) to the Actuation published, and
``loop_latency_us`` from engine cycle k received, which adds the agents and their DDS hops. ``/diagnostics``
(``h2df_agent: selector``) once a second and at once on a switch to the fallback: the cycles per source, the
rejections per agent and reason, late and dropped inputs, the agents (and the request) it no longer waits for.

A bad parameter or artifact is reported in one line and the node exits with status 2 before subscribing.
"""

from __future__ import annotations

import pathlib
import time
from dataclasses import fields

import numpy as np
from h2df_msgs.msg import Actuation, EngineCycle, LoadReference, PolicyAction, SelectorStatus
from h2df_common import signals
from h2df_common.graph import (ACTUATION_TOPIC, CANDIDATE_TOPIC, CYCLE_QOS, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC,
                              SELECTOR_STATUS_TOPIC, DiagnosticsPublisher, check_parameters, create_publisher,
                              create_subscription, declare_parameter, run_node)
from h2df_plant.gru import DEFAULT_PLANT_DIR, load_plant
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from h2df_agent.fallback_map import DEFAULT_FALLBACK_MAP_DIR, load_fallback_map
from h2df_agent.policy import plant_sha256
from h2df_agent.selector import OPERATING_STATES, EngineInput, Selector, SelectorConfig
from h2df_agent.selector_core import Decided, SelectorCore, inputs_record

DIAGNOSTIC_NAME = "h2df_agent: selector"
"""The name of its status on /diagnostics."""
DEFAULT_DEADLINE_S = 0.04
"""Half an engine cycle (0.08 s)."""
CONFIG_PARAMETERS = {
    "arbitration": ("how the agents are ordered each cycle: predicted_cost (cheapest predicted cost first) | "
                    "operating_state (the operating state's order)", None),
    "margin": ("a candidate passes if its one-step prediction keeps every output <= (1 - margin) x hard limit",
               (0.0, 1.0)),
    "steady_order": ("agents in cascade order in steady state (others follow in agents order)", None),
    "transient_order": ("agents in cascade order while the request moves or is not met", None),
    "near_limit_order": ("agents in cascade order near an output limit", None),
    "transient_step_bar": ("transient when the request changes by more than this per cycle, bar", (0.0, None)),
    "transient_error_bar": ("transient when request(k+1) - IMEP(k) exceeds this, bar", (0.0, None)),
    "near_limit_fraction": ("near a limit when an output (measured, or predicted with the actuation held) "
                            "exceeds this fraction of its soft limit", (0.0, None)),
    "refine": ("apply the cheapest of the chosen agent's candidate and its neighbours by the predicted cost", None),
    "refine_actuators": ("actuators the refinement's neighbours move, each alone and all together", None),
    "refine_steps": ("sizes of the neighbours' moves from the agent's candidate, in rate limits, up and down", None),
    "disturbance_cycles": ("time constant of the disturbance estimate (measured minus predicted outputs) that "
                           "corrects the predicted costs, and of the tracking error that tells a held offset, "
                           "cycles", (1.0, None)),
    "offset_error_bar": ("a held offset: in steady state, the averaged tracking error beyond this, bar", (0.0, None)),
    "offset_horizon_cycles": ("while an offset is held, the change of offset_actuators is charged 1/this; 1: never",
                              (1.0, None)),
    "offset_actuators": ("actuators whose change is discounted while an offset is held", None),
    "in_model_range": ("actuators kept within the range of the data the observer model was fitted on (bounds "
                       "inside the actuators' own; none for a model whose range is not known)", None),
    "variability_z": ("a candidate's prediction, corrected by the disturbance estimate, times exp(variability_z x "
                      "the measured spread of the model's logarithmic error) must stay under each hard limit "
                      "(IMEP's plus variability_z x its spread in bar); 0: the disturbance alone", (0.0, None)),
    "variability_cycles": ("time constant of that measured spread, cycles", (1.0, None)),
}
"""Description and bounds of each parameter that is a field of SelectorConfig (besides agents)."""


class SelectorNode(Node):
    """Publishes ``Actuation`` and ``SelectorStatus`` once per engine cycle (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__("selector")
        agents = declare_parameter(self, "agents", list(SelectorConfig().agents),
                                   "agents whose candidates are awaited; [] for none")
        defaults = SelectorConfig(agents=tuple(agents))   # the orders cut to the agents
        deadline_s = declare_parameter(self, "deadline_s", DEFAULT_DEADLINE_S, "longest wait after an engine "
                                       "cycle for the request and the candidates, s", bounds=(0.001, 10.0))
        force = declare_parameter(self, "force", "", "'' (the cascade decides) | an agent's name | fallback; "
                                                     "settable at run time", dynamic=True)
        observer = declare_parameter(self, "observer", "", "GRU plant artifact of the one-step prediction; "
                                                           "empty: the shipped plant")
        fallback_path = declare_parameter(self, "fallback_map", "", "fallback map artifact; empty: the shipped map")
        settings = {}
        for field in fields(SelectorConfig):
            if field.name != "agents":
                default = getattr(defaults, field.name)
                description, bounds = CONFIG_PARAMETERS[field.name]
                value = declare_parameter(self, field.name, list(default) if isinstance(default, tuple) else default,
                                          description, bounds=bounds)
                settings[field.name] = tuple(value) if isinstance(value, list) else value
        check_parameters(self)

        config = SelectorConfig(agents=defaults.agents, **settings)
        observer_dir = pathlib.Path(observer) if observer else DEFAULT_PLANT_DIR
        fallback_map = load_fallback_map(fallback_path or DEFAULT_FALLBACK_MAP_DIR)
        self._core = SelectorCore(Selector(config, load_plant(observer_dir), fallback_map), deadline_s)
        self._core.selector.force = force

        self._actuation = create_publisher(self, Actuation, ACTUATION_TOPIC, CYCLE_QOS)
        self._actuation_message = Actuation()
        """Each decision's message, every field filled anew (a publish copies it out; filling one costs a third of
        making one)."""
        self._status = create_publisher(self, SelectorStatus, SELECTOR_STATUS_TOPIC, CYCLE_QOS)
        self._status_message = SelectorStatus()
        """Each decision's status, every field but the header's frame_id filled anew (as the Actuation)."""
        self._diagnostics = DiagnosticsPublisher(self, DIAGNOSTIC_NAME, "selector")
        create_subscription(self, EngineCycle, ENGINE_CYCLE_TOPIC, self._on_engine_cycle, CYCLE_QOS)
        create_subscription(self, LoadReference, REFERENCE_TOPIC, self._on_reference, CYCLE_QOS)
        create_subscription(self, PolicyAction, CANDIDATE_TOPIC, self._on_candidate, CYCLE_QOS)
        # The deadline, on the monotonic clock the core's times come from; armed for the pending cycle only.
        self._deadline = self.create_timer(deadline_s, self._on_deadline, clock=Clock(clock_type=ClockType.STEADY_TIME),
                                           autostart=False)
        self._armed_ns: int | None = None
        self.create_timer(1.0, self.publish_status)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        verified_with = fallback_map.spec["plant"]
        if verified_with["sha256"] != plant_sha256(observer_dir):
            self.get_logger().warning(f"the fallback map was verified with another plant ({verified_with['path']}) "
                                      f"than the observer {observer_dir}; its actuation is still checked")
        cascade = ", ".join(f"{state} {list(config.order(state))}" for state in OPERATING_STATES)
        self.get_logger().info(f"agents {list(config.agents)}, deadline {deadline_s} s, margin {config.margin}, "
                               f"orders: {cascade}{f', forced {force}' if force else ''}")

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        """Accept a new ``force`` if it names a configured agent, ``fallback`` or nothing; refuse it otherwise."""
        for parameter in parameters:
            if parameter.name == "force":
                try:
                    self._core.selector.force = parameter.value
                except ValueError as error:
                    return SetParametersResult(successful=False, reason=str(error))
                self.get_logger().info(f"force set to {parameter.value!r}")
        return SetParametersResult(successful=True)

    def _on_engine_cycle(self, message: EngineCycle) -> None:
        engine = EngineInput(cycle=message.cycle,
                             outputs=np.array([getattr(message, f) for f in signals.OUTPUT_FIELDS]),
                             applied=np.array([getattr(message, f) for f in signals.ACTUATOR_FIELDS]),
                             stale=bool(message.status_flags & EngineCycle.STATUS_STALE))
        self._after(self._core.on_engine_cycle(engine, time.monotonic_ns()))

    def _on_reference(self, message: LoadReference) -> None:
        self._after(self._core.on_reference(message.cycle, message.imep_ref_bar, time.monotonic_ns()))

    def _on_candidate(self, message: PolicyAction) -> None:
        actuation = np.array([getattr(message, f) for f in signals.ACTUATOR_FIELDS])
        self._after(self._core.on_candidate(message.agent, message.cycle, actuation, time.monotonic_ns(),
                                            message.answers_cycle))

    def _on_deadline(self) -> None:
        self._armed_ns = None   # fired: arm again if the cycle is still pending (a timer that fired early)
        self._after(self._core.on_deadline(time.monotonic_ns()))

    def _after(self, decided: Decided | None) -> None:
        """Publish a decision, if one was made; keep the deadline timer on the pending cycle's deadline."""
        if decided is not None:
            self._publish(decided)
        deadline_ns = self._core.deadline_ns
        if deadline_ns is None:
            self._deadline.cancel()
        elif deadline_ns != self._armed_ns:
            self._deadline.timer_period_ns = max(1, deadline_ns - time.monotonic_ns())
            self._deadline.reset()
        self._armed_ns = deadline_ns

    def _publish(self, decided: Decided) -> None:
        """``Actuation``, then ``SelectorStatus`` with both latencies; the diagnostics on a switch to the fallback."""
        decision = decided.decision
        stamp = self.get_clock().now().to_msg()
        actuation = self._actuation_message
        actuation.cycle = decision.cycle
        actuation.answers_cycle = decision.answers_cycle
        actuation.source = decision.source
        actuation.agent = decision.agent
        actuation.shield_flags = decision.shield_flags
        for name, value in zip(signals.ACTUATOR_FIELDS, decision.actuation):
            setattr(actuation, name, float(value))
        actuation.header.stamp = stamp
        self._actuation.publish(actuation)
        published_ns = time.monotonic_ns()

        status = self._status_message
        fields = dict(cycle=decision.cycle, answers_cycle=decision.answers_cycle, source=decision.source,
                      chosen=decision.chosen, leader=decision.leader, reason=decision.reason,
                      operating_state=decision.operating_state, candidates=list(decision.candidates),
                      rejections=list(decision.rejections), shield_flags=decision.shield_flags,
                      interventions=decision.interventions,
                      turnaround_us=(published_ns - decided.last_input_ns) / 1e3,
                      loop_latency_us=(published_ns - decided.engine_received_ns) / 1e3,
                      **inputs_record(decided),
                      **{f"predicted_{name}": float(value)
                         for name, value in zip(signals.OUTPUT_FIELDS, decision.predicted)})
        for name, value in fields.items():
            setattr(status, name, value)
        status.header.stamp = stamp
        self._status.publish(status)
        if decided.switched_to_fallback:
            self.publish_status()

    def publish_status(self) -> None:
        """The selector's counts and latest decision on /diagnostics now (once a second, and once more as it stops)."""
        self._diagnostics.publish(self._core.health())


def main(args: list[str] | None = None) -> None:
    run_node(SelectorNode, args, cycle_critical=True, last_status=SelectorNode.publish_status)


if __name__ == "__main__":
    main()
