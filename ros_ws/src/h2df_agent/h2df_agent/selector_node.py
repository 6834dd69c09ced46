"""The selector node: the one publisher of ``/h2df/actuation``, the cascade over the agents' candidates with the shield.

``ros2 run h2df_agent selector_node`` (node name ``selector``) with parameters:

- ``agents``: the agents whose candidates it waits for (``[ppo, td3]``; ``[]``: none, the fallback map drives).
- ``deadline_s``: how long after engine cycle k arrived it waits for the request for k+1 and every agent's
  candidate (default 0.04 s, half an engine cycle: the other half is left for the actuation to reach the
  plant before its next 0.08 s tick). It decides as soon as all of them are in, else at the deadline with
  what it has; a candidate that comes later is counted as late.
- ``force``: ``""`` (the cascade decides), an agent's name or ``fallback``; settable at run time
  (``ros2 param set /selector force td3``), other values are refused with the reason.
- ``observer``: the GRU plant artifact of the one-step prediction (``""``: the shipped plant).
- ``fallback_map``: the fallback map artifact (``""``: the shipped ``h2df_agent/data/fallback_map``).
- ``margin``, ``steady_order``, ``transient_order``, ``near_limit_order``, ``transient_step_bar``,
  ``transient_error_bar``, ``near_limit_fraction``: the fields of
  :class:`h2df_agent.selector.SelectorConfig`, where the cascade, the operating-state rule and their
  measured defaults are described. An order left out is the measured one cut to ``agents``; an order
  naming an agent that is not in ``agents`` (a typo) is refused.

Per engine cycle k (``/h2df/engine_cycle``) it takes the load request for k+1 (``/h2df/reference``) and the
``PolicyAction`` candidates for k+1 (``/h2df/candidates``), decides with :class:`h2df_agent.selector.Selector`
and publishes ``Actuation`` (cycle k+1) on ``/h2df/actuation`` and then ``SelectorStatus`` on
``/h2df/selector_status``, both stamped when published. Two latencies go with each status (monotonic clock):
``turnaround_us``, the selector's own, from the last input it waited for (the candidate or request that
completed the decision, engine cycle k if that came last, or the deadline firing) received to the Actuation
published; and ``loop_latency_us``, from engine cycle k received to the Actuation published, which adds the
agents and their DDS hops (what the engine sees). If engine cycle k+1 arrives before the decision
for k+1 was made, that decision is dropped (the plant has moved on) and counted. ``/diagnostics``
(``h2df_agent: selector``) once a second and at once on a switch to the fallback: the cycles per source,
the rejections per agent and reason, late candidates.

A bad parameter or artifact is reported in one line and the node exits with status 2 before subscribing.
"""

from __future__ import annotations

import math
import pathlib
import time
from collections import Counter
from dataclasses import dataclass, fields

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from h2df_msgs.msg import Actuation, EngineCycle, LoadReference, PolicyAction, SelectorStatus
from h2df_plant import signals
from h2df_plant.graph import (ACTUATION_TOPIC, CANDIDATE_TOPIC, CYCLE_QOS, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC,
                              REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC, run_node)
from h2df_plant.gru import DEFAULT_PLANT_DIR, load_plant
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.node import Node
from rclpy.parameter import Parameter

from h2df_agent.fallback_map import DEFAULT_FALLBACK_MAP_DIR, load_fallback_map
from h2df_agent.policy import plant_sha256
from h2df_agent.selector import FALLBACK, OPERATING_STATES, Decision, EngineInput, Selector, SelectorConfig

DEFAULT_DEADLINE_S = 0.04
"""Half an engine cycle (0.08 s)."""
WINDOW = 256
"""Most requests and candidate cycles kept for cycles not yet decided; the oldest go."""
DESCRIPTIONS = {
    "margin": "a candidate passes if its one-step prediction keeps every output <= (1 - margin) x hard limit",
    "steady_order": "agents in cascade order in steady state (others follow in agents order)",
    "transient_order": "agents in cascade order while the request moves or is not met",
    "near_limit_order": "agents in cascade order near an output limit",
    "transient_step_bar": "transient when the request changes by more than this per cycle, bar",
    "transient_error_bar": "transient when request(k+1) - IMEP(k) exceeds this, bar",
    "near_limit_fraction": "near a limit when an output (measured, or predicted with the actuation held) "
                           "exceeds this fraction of its soft limit",
}
"""Descriptions of the parameters that are fields of SelectorConfig (besides agents)."""


@dataclass
class _Pending:
    """Engine cycle k, waiting for its decision for k+1."""

    engine: EngineInput
    received_monotonic_ns: int


class SelectorNode(Node):
    """Publishes ``Actuation`` and ``SelectorStatus`` once per engine cycle (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__("selector")
        agents = self._parameter("agents", list(SelectorConfig().agents),
                                 "agents whose candidates are awaited; [] for none")
        defaults = SelectorConfig(agents=tuple(agents or ()))   # [] arrives as None; the orders cut to the agents
        deadline_s = self._parameter("deadline_s", DEFAULT_DEADLINE_S,
                                     "longest wait after an engine cycle for the request and the candidates, s")
        force = self._parameter("force", "", "'' (the cascade decides) | an agent's name | fallback; "
                                             "settable at run time", read_only=False)
        observer = self._parameter("observer", "", "GRU plant artifact of the one-step prediction; "
                                                   "empty: the shipped plant")
        fallback_path = self._parameter("fallback_map", "", "fallback map artifact; empty: the shipped map")
        settings = {f.name: self._parameter(f.name, _parameter_value(getattr(defaults, f.name)),
                                            DESCRIPTIONS[f.name])
                    for f in fields(SelectorConfig) if f.name != "agents"}

        if not (math.isfinite(deadline_s) and deadline_s > 0.0):
            raise ValueError(f"parameter deadline_s={deadline_s} must be a positive number of seconds")
        orders = {name: tuple(value or ()) for name, value in settings.items() if name.endswith("_order")}
        config = SelectorConfig(agents=defaults.agents, **{**settings, **orders})
        observer_dir = pathlib.Path(observer) if observer else DEFAULT_PLANT_DIR
        fallback_map = load_fallback_map(fallback_path or DEFAULT_FALLBACK_MAP_DIR)
        self._selector = Selector(config, load_plant(observer_dir), fallback_map)
        self._selector.force = force

        self._actuation = self.create_publisher(Actuation, ACTUATION_TOPIC, CYCLE_QOS)
        self._status = self.create_publisher(SelectorStatus, SELECTOR_STATUS_TOPIC, CYCLE_QOS)
        self._diagnostics = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        self.create_subscription(EngineCycle, ENGINE_CYCLE_TOPIC, self._on_engine_cycle, CYCLE_QOS)
        self.create_subscription(LoadReference, REFERENCE_TOPIC, self._on_reference, CYCLE_QOS)
        self.create_subscription(PolicyAction, CANDIDATE_TOPIC, self._on_candidate, CYCLE_QOS)
        self._deadline = self.create_timer(deadline_s, self._on_deadline)
        self._deadline.cancel()
        self.create_timer(1.0, self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._pending: _Pending | None = None
        self._last_engine_cycle: int | None = None
        self._decided: int | None = None              # the last cycle (k+1) decided
        self._references: dict[int, float] = {}       # cycle -> request [bar]
        self._candidates: dict[int, dict[str, np.ndarray]] = {}   # cycle -> agent -> actuation
        self._counts: Counter[str] = Counter()
        self._last: Decision | None = None

        verified_with = fallback_map.spec["plant"]
        if verified_with["sha256"] != plant_sha256(observer_dir):
            self.get_logger().warning(f"the fallback map was verified with another plant ({verified_with['path']}) "
                                      f"than the observer {observer_dir}; its actuation is still checked")
        cascade = ", ".join(f"{state} {list(config.order(state))}" for state in OPERATING_STATES)
        self.get_logger().info(f"agents {list(config.agents)}, deadline {deadline_s} s, margin {config.margin}, "
                               f"orders: {cascade}{f', forced {force}' if force else ''}")

    def _parameter(self, name: str, default, description: str, read_only: bool = True):
        """The value of the declared parameter ``name``; ``ValueError`` if it was given with another type."""
        try:
            return self.declare_parameter(
                name, default, ParameterDescriptor(description=description, read_only=read_only)).value
        except InvalidParameterTypeException as error:
            kind = "list" if default is Parameter.Type.STRING_ARRAY else type(default).__name__
            raise ValueError(f"{error}; give {name} as a {kind}") from None

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        """Accept a new ``force`` if it names a configured agent, ``fallback`` or nothing; refuse it otherwise."""
        for parameter in parameters:
            if parameter.name == "force":
                try:
                    self._selector.force = parameter.value
                except ValueError as error:
                    return SetParametersResult(successful=False, reason=str(error))
                self.get_logger().info(f"force set to {parameter.value!r}")
        return SetParametersResult(successful=True)

    def _on_engine_cycle(self, message: EngineCycle) -> None:
        received_ns = time.monotonic_ns()
        if self._last_engine_cycle is not None and message.cycle <= self._last_engine_cycle:
            self._counts["ignored_engine_cycles"] += 1
            return
        if self._pending is not None:
            self._counts["dropped_decisions"] += 1
        self._last_engine_cycle = message.cycle
        engine = EngineInput(cycle=message.cycle,
                             outputs=np.array([getattr(message, f) for f in signals.OUTPUT_FIELDS]),
                             applied=np.array([getattr(message, f) for f in signals.ACTUATOR_FIELDS]),
                             stale=bool(message.status_flags & EngineCycle.STATUS_STALE))
        self._pending = _Pending(engine, received_ns)
        self._deadline.reset()
        self._decide_if_complete(received_ns)

    def _on_reference(self, message: LoadReference) -> None:
        received_ns = time.monotonic_ns()
        if self._decided is not None and message.cycle <= self._decided:
            self._counts["late_references"] += 1
            return
        self._references[message.cycle] = message.imep_ref_bar
        _keep_newest(self._references)
        self._decide_if_complete(received_ns)

    def _on_candidate(self, message: PolicyAction) -> None:
        received_ns = time.monotonic_ns()
        if message.agent not in self._selector.config.agents:
            self._counts[f"candidates_from_unknown_agent_{message.agent}"] += 1
            return
        if self._decided is not None and message.cycle <= self._decided:
            self._counts[f"late_candidates_{message.agent}"] += 1
            return
        self._candidates.setdefault(message.cycle, {})[message.agent] = np.array(
            [getattr(message, f) for f in signals.ACTUATOR_FIELDS])
        _keep_newest(self._candidates)
        self._decide_if_complete(received_ns)

    def _awaited(self) -> tuple[str, ...]:
        """The agents whose candidates the pending decision waits for."""
        force = self._selector.force
        if force == FALLBACK:
            return ()
        return (force,) if force else self._selector.config.agents

    def _decide_if_complete(self, received_ns: int) -> None:
        """Decide now if the pending decision has all it waits for; ``received_ns``: when the input just taken came."""
        if self._pending is None:
            return
        cycle = self._pending.engine.cycle + 1
        arrived = self._candidates.get(cycle, {})
        if cycle in self._references and all(agent in arrived for agent in self._awaited()):
            self._decide(received_ns)

    def _on_deadline(self) -> None:
        fired_ns = time.monotonic_ns()
        self._deadline.cancel()
        if self._pending is not None:
            self._counts["decisions_at_deadline"] += 1
            self._decide(fired_ns)

    def _decide(self, last_input_ns: int) -> None:
        """Decide the pending cycle and publish it; ``last_input_ns``: when the input that let it decide came."""
        pending, self._pending = self._pending, None
        self._deadline.cancel()
        cycle = pending.engine.cycle + 1
        decision = self._selector.decide(pending.engine, self._references.get(cycle),
                                         self._candidates.get(cycle, {}))
        self._decided = cycle
        for table in (self._references, self._candidates):
            for old in [c for c in table if c <= cycle]:
                del table[old]

        stamp = self.get_clock().now().to_msg()
        actuation = Actuation(cycle=cycle, answers_cycle=decision.answers_cycle, source=decision.source,
                              agent=decision.agent, shield_flags=decision.shield_flags)
        for name, value in zip(signals.ACTUATOR_FIELDS, decision.actuation):
            setattr(actuation, name, float(value))
        actuation.header.stamp = stamp
        self._actuation.publish(actuation)
        published_ns = time.monotonic_ns()

        status = SelectorStatus(cycle=cycle, answers_cycle=decision.answers_cycle, source=decision.source,
                                chosen=decision.chosen, leader=decision.leader, reason=decision.reason,
                                operating_state=decision.operating_state, candidates=list(decision.candidates),
                                rejections=list(decision.rejections), shield_flags=decision.shield_flags,
                                interventions=decision.interventions,
                                turnaround_us=(published_ns - last_input_ns) / 1e3,
                                loop_latency_us=(published_ns - pending.received_monotonic_ns) / 1e3)
        for name, value in zip(signals.OUTPUT_FIELDS, decision.predicted):
            setattr(status, f"predicted_{name}", float(value))
        status.header.stamp = stamp
        self._status.publish(status)

        switched = decision.chosen == FALLBACK and (self._last is None or self._last.chosen != FALLBACK)
        self._count(decision)
        self._last = decision
        if switched:
            self._publish_diagnostics()

    def _count(self, decision: Decision) -> None:
        counts = self._counts
        counts["decisions"] += 1
        counts[f"cycles_{decision.chosen}"] += 1
        for agent, why in zip(decision.candidates, decision.rejections):
            if why:
                counts[f"rejected_{agent}_{why.split(' ')[0].replace('-', '_')}"] += 1

    def _publish_diagnostics(self) -> None:
        last = self._last
        if last is None:
            level, text = DiagnosticStatus.OK, "waiting for engine cycles"
        else:
            level = DiagnosticStatus.OK if last.agent else DiagnosticStatus.WARN
            text = f"cycle {last.cycle}: {last.chosen} ({last.reason})"
        status = DiagnosticStatus(name="h2df_agent: selector", hardware_id="selector", level=level, message=text)
        values = {"force": self._selector.force, "last_cycle": last.cycle if last else None,
                  "operating_state": last.operating_state if last else "", **dict(sorted(self._counts.items()))}
        status.values = [KeyValue(key=key, value=str(value)) for key, value in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics.publish(array)


def _parameter_value(value):
    """A SelectorConfig default as a ROS parameter value: tuples as lists, an empty one as a string array not
    yet set (rclpy would type an empty list as bytes, and then refuse agent names given for it)."""
    if isinstance(value, tuple):
        return list(value) if value else Parameter.Type.STRING_ARRAY
    return value


def _keep_newest(table: dict) -> None:
    """Drop the oldest cycles of ``table`` beyond :data:`WINDOW`."""
    while len(table) > WINDOW:
        del table[min(table)]


def main(args: list[str] | None = None) -> None:
    run_node(SelectorNode, args, cycle_critical=True)


if __name__ == "__main__":
    main()
