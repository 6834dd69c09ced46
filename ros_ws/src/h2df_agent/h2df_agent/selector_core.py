"""The selector node's core without ROS: each engine cycle paired with its request and candidates, and decided by
its deadline.

Engine cycle k (:meth:`SelectorCore.on_engine_cycle`) waits for the load request for k+1
(:meth:`~SelectorCore.on_reference`) and the candidate for k+1 of every awaited agent
(:meth:`~SelectorCore.on_candidate`), which may come in any order, also before k. Once all are in,
:class:`~h2df_agent.selector.Selector` decides at once (each input before the last was weighed as it came,
``Selector.prepare``, so the decision has the last one left); otherwise the cycle is decided at its deadline
(:meth:`~SelectorCore.on_deadline`) with what arrived. The deadline (:attr:`~SelectorCore.deadline_ns`) is set
when engine cycle k arrives, ``deadline_s`` later, and no input moves it: an agent that is gone or silent costs
its cycle no wait past the deadline. The awaited agents are the configured ones, only the forced one, or none
when the fallback is forced, less the silent ones: an agent whose candidate was missing from a decision is
silent, and no later decision waits for it, until a candidate of its own arrives again (in time or late). So an
agent that died costs one cycle's wait to the deadline, and none after it; a late candidate is still taken if it
comes before the decision. The request is awaited the same way: after a decision without its request (the
reference node gone), none waits for one until a request arrives again.

What does not fit is counted (:attr:`~SelectorCore.counts`, the values of :meth:`~SelectorCore.health`):

- ``ignored_engine_cycles``: an engine cycle not above the last one;
- ``dropped_decisions``: engine cycle k+1 came before k was decided; k is not decided (the plant moved on);
- ``late_references``, ``late_candidates_<agent>``: an input for a cycle already decided;
- ``candidates_from_unknown_agent_<agent>``: a candidate of an agent that is not configured;
- ``decisions``, ``decisions_at_deadline``, ``cycles_<chosen>`` and ``rejected_<agent>_<reason>`` for what was
  decided;
- ``silent_<agent>``, ``silent_reference``: the times an agent or the reference fell silent (its candidate or
  request missing from a decision, none since).

Requests and candidates are kept for at most :data:`WINDOW` cycles not yet decided. Times are monotonic
nanoseconds, given by the caller.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from h2df_common.diagnostics import OK, WARN, Health
from h2df_common.signals import ACTUATOR_FIELDS

from h2df_agent.selector import FALLBACK, Decision, EngineInput, Selector

WINDOW = 256
"""Most requests and candidate cycles kept for cycles not yet decided; the oldest go."""


@dataclass(frozen=True)
class Offer:
    """One agent's candidate for a cycle, as it arrived."""

    actuation: np.ndarray
    """(4,) the actuation offered, message units, before the shield."""
    answers_cycle: int
    """The engine cycle the agent computed it from."""


@dataclass(frozen=True)
class Decided:
    """A decision for cycle k+1, what it was given, and the times its two latencies are measured from."""

    decision: Decision
    offered: Mapping[str, Offer]
    """Agent -> its candidate for k+1 that arrived before the decision: all the decision saw of the agents."""
    engine_received_ns: int
    """When engine cycle k arrived: the start of the loop latency."""
    last_input_ns: int
    """When the input that completed the decision arrived, or the deadline passed: the start of the turnaround."""
    switched_to_fallback: bool
    """The fallback was chosen after a cycle that did not choose it (the first decision included)."""


@dataclass(frozen=True)
class _Pending:
    """Engine cycle k, waiting for its decision for k+1."""

    engine: EngineInput
    received_ns: int
    deadline_ns: int


class SelectorCore:
    """One decision per engine cycle by its deadline; ``selector`` decides, this core pairs and counts."""

    def __init__(self, selector: Selector, deadline_s: float) -> None:
        if not (math.isfinite(deadline_s) and deadline_s > 0.0):
            raise ValueError(f"deadline_s={deadline_s} must be a positive number of seconds")
        self.selector = selector
        self.deadline_s = deadline_s
        self.counts: Counter[str] = Counter()
        self.last: Decision | None = None
        """The latest decision."""
        self._pending: _Pending | None = None
        self._last_engine_cycle: int | None = None
        self._decided: int | None = None                              # the last cycle (k+1) decided
        self._references: dict[int, float] = {}                       # cycle -> request [bar]
        self._candidates: dict[int, dict[str, Offer]] = {}            # cycle -> agent -> its candidate
        self._silent: set[str] = set()                                # agents not heard since a decision missed them
        self._reference_silent = False                                # no request since a decision missed its own

    @property
    def deadline_ns(self) -> int | None:
        """When the pending engine cycle is decided at the latest; ``None`` when none is pending."""
        return None if self._pending is None else self._pending.deadline_ns

    @property
    def silent(self) -> frozenset[str]:
        """The agents no decision waits for: a decision missed their candidate, and none of theirs came since."""
        return frozenset(self._silent)

    @property
    def reference_silent(self) -> bool:
        """Whether no decision waits for the request: a decision missed its request, and none came since."""
        return self._reference_silent

    def awaited(self) -> tuple[str, ...]:
        """The agents whose candidates a decision waits for (the silent ones left out)."""
        force = self.selector.force
        if force == FALLBACK:
            return ()
        return tuple(a for a in ((force,) if force else self.selector.config.agents) if a not in self._silent)

    def on_engine_cycle(self, engine: EngineInput, now_ns: int) -> Decided | None:
        """Take engine cycle k; its decision if everything for k+1 is already in."""
        if self._last_engine_cycle is not None and engine.cycle <= self._last_engine_cycle:
            self.counts["ignored_engine_cycles"] += 1
            return None
        if self._pending is not None:
            self.counts["dropped_decisions"] += 1
        self._last_engine_cycle = engine.cycle
        self._pending = _Pending(engine, now_ns, now_ns + round(self.deadline_s * 1e9))
        return self._decide_if_complete(now_ns)

    def on_reference(self, cycle: int, imep_ref_bar: float, now_ns: int) -> Decided | None:
        """Take the load request for ``cycle``; the pending decision if it completes it. Any request, a late one too,
        makes the request awaited again."""
        self._reference_silent = False
        if self._decided is not None and cycle <= self._decided:
            self.counts["late_references"] += 1
            return None
        self._references[cycle] = imep_ref_bar
        _keep_newest(self._references)
        return self._decide_if_complete(now_ns)

    def on_candidate(self, agent: str, cycle: int, actuation: np.ndarray, now_ns: int,
                     answers_cycle: int | None = None) -> Decided | None:
        """Take ``agent``'s candidate actuation (4,) for ``cycle``, computed from engine cycle ``answers_cycle``
        (``None``: ``cycle - 1``); the pending decision if it completes it. Any candidate of a silent agent, late
        ones too, makes it awaited again."""
        if agent not in self.selector.config.agents:
            self.counts[f"candidates_from_unknown_agent_{agent}"] += 1
            return None
        self._silent.discard(agent)
        if self._decided is not None and cycle <= self._decided:
            self.counts[f"late_candidates_{agent}"] += 1
            return None
        offer = Offer(np.asarray(actuation, dtype=float), cycle - 1 if answers_cycle is None else answers_cycle)
        self._candidates.setdefault(cycle, {})[agent] = offer
        _keep_newest(self._candidates)
        return self._decide_if_complete(now_ns)

    def on_deadline(self, now_ns: int) -> Decided | None:
        """The pending decision, made with what arrived, if its deadline has passed at ``now_ns``; else ``None``."""
        if self._pending is None or now_ns < self._pending.deadline_ns:
            return None
        self.counts["decisions_at_deadline"] += 1
        return self._decide(now_ns)

    def health(self) -> Health:
        """The latest decision and every count: OK while an agent drives (or none yet), WARN otherwise."""
        last = self.last
        if last is None:
            level, text = OK, "waiting for engine cycles"
        else:
            level = OK if last.agent else WARN
            text = f"cycle {last.cycle}: {last.chosen} ({last.reason})"
        return Health(level, text, {"force": self.selector.force, "last_cycle": last.cycle if last else None,
                                    "operating_state": last.operating_state if last else "",
                                    "silent_agents": " ".join(sorted(self._silent)),
                                    "reference_silent": self._reference_silent,
                                    **dict(sorted(self.counts.items()))})

    def _decide_if_complete(self, now_ns: int) -> Decided | None:
        """Decide the pending cycle if its request and every awaited candidate are in (``now_ns``: the last input);
        else weigh what is in (:meth:`Selector.prepare`), while the rest is still to come, so that the decision
        has only the last input left to weigh."""
        if self._pending is None:
            return None
        cycle = self._pending.engine.cycle + 1
        arrived = self._candidates.get(cycle, {})
        if (cycle in self._references or self._reference_silent) and all(a in arrived for a in self.awaited()):
            return self._decide(now_ns)
        self.selector.prepare(self._pending.engine, self._references.get(cycle),
                              {agent: offer.actuation for agent, offer in arrived.items()},
                              request_awaited=not self._reference_silent)
        return None

    def _decide(self, last_input_ns: int) -> Decided:
        pending, self._pending = self._pending, None
        cycle = pending.engine.cycle + 1
        offered = self._candidates.get(cycle, {})
        decision = self.selector.decide(pending.engine, self._references.get(cycle),
                                        {agent: offer.actuation for agent, offer in offered.items()})
        self._decided = cycle
        missed = [agent for agent in self.awaited() if agent not in offered]
        if cycle not in self._references and not self._reference_silent:
            self._reference_silent = True
            self.counts["silent_reference"] += 1
        self._silent.difference_update(offered)
        self._silent.update(missed)
        for agent in missed:
            self.counts[f"silent_{agent}"] += 1
        for table in (self._references, self._candidates):
            for old in [c for c in table if c <= cycle]:
                del table[old]
        switched = decision.chosen == FALLBACK and (self.last is None or self.last.chosen != FALLBACK)
        self._count(decision)
        self.last = decision
        return Decided(decision, offered, pending.received_ns, last_input_ns, switched)

    def _count(self, decision: Decision) -> None:
        counts = self.counts
        counts["decisions"] += 1
        counts[f"cycles_{decision.chosen}"] += 1
        for agent, why in zip(decision.candidates, decision.rejections):
            if why:
                counts[f"rejected_{agent}_{why.split(' ')[0].replace('-', '_')}"] += 1


def inputs_record(decided: Decided) -> dict[str, object]:
    """The ``SelectorStatus`` fields that put on record what ``decided`` acted on besides the engine cycle: per
    candidate whether it was ``offered`` and its ``predicted_costs``; the request (``reference_imep_bar``); the chosen
    agent's candidate as it arrived (``chosen_answers_cycle``, ``chosen_<actuator>``; 0 and NaN unless an agent)."""
    decision = decided.decision
    costs = decision.costs or (math.nan,) * len(decision.candidates)
    chosen = decided.offered.get(decision.agent)
    values = chosen.actuation if chosen is not None else np.full(len(ACTUATOR_FIELDS), math.nan)
    return {"offered": [agent in decided.offered for agent in decision.candidates],
            "predicted_costs": [float(cost) for cost in costs], "reference_imep_bar": float(decision.reference_bar),
            "chosen_answers_cycle": chosen.answers_cycle if chosen is not None else 0,
            **{f"chosen_{name}": float(value) for name, value in zip(ACTUATOR_FIELDS, values)}}


def _keep_newest(table: dict) -> None:
    """Drop the oldest cycles of ``table`` beyond :data:`WINDOW`."""
    while len(table) > WINDOW:
        del table[min(table)]
