"""The selector node's core, without ROS: which inputs each decision gets, when it is made (as soon as everything
is in, else at the cycle's deadline, never later for an agent that is gone, and without waiting once it fell
silent), what is counted, and what each decision puts on record."""

from __future__ import annotations

import math

import numpy as np
import pytest
from h2df_agent.fallback_map import load_fallback_map
from h2df_agent.selector import FALLBACK, EngineInput, Selector, SelectorConfig
from h2df_agent.selector_core import WINDOW, SelectorCore, inputs_record
from h2df_common.diagnostics import OK, WARN
from h2df_plant.gru import load_plant
from h2df_common.signals import ACTUATOR_FIELDS
from h2df_plant.plant_core import GruPlantSimulation

DEADLINE_S = 0.04
DEADLINE_NS = 40_000_000
MS = 1_000_000
AGENTS = ("ppo", "td3")


class RecordingSelector(Selector):
    """The real selector, keeping what each decision was given: (engine cycle, request, candidates)."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.given: list[tuple[int, float | None, dict[str, np.ndarray]]] = []

    def decide(self, engine, reference, candidates):
        self.given.append((engine.cycle, reference, dict(candidates)))
        return super().decide(engine, reference, candidates)


@pytest.fixture(scope="module")
def plant(plant_dir):
    return load_plant(plant_dir)


@pytest.fixture(scope="module")
def engine_cycles(plant):
    """Engine cycles 0..99 of the GRU surrogate held at the base calibration."""
    simulation = GruPlantSimulation(plant)
    records = [simulation.advance(None) for _ in range(100)]
    return [EngineInput(cycle=r.cycle, outputs=r.outputs, applied=r.applied) for r in records]


@pytest.fixture
def core(plant):
    return SelectorCore(RecordingSelector(SelectorConfig(agents=AGENTS), plant, load_fallback_map()), DEADLINE_S)


def request(engine: EngineInput) -> float:
    return float(engine.outputs[0])


def test_a_cycle_is_decided_when_its_last_input_arrives_in_any_order(core, engine_cycles):
    engine = engine_cycles[0]
    t0 = 1_000 * MS
    assert core.on_reference(1, request(engine), t0 - 3 * MS) is None          # inputs for k+1 may come before k
    assert core.on_candidate("td3", 1, engine.applied, t0 - 2 * MS) is None
    assert core.on_engine_cycle(engine, t0) is None
    assert core.deadline_ns == t0 + DEADLINE_NS
    decided = core.on_candidate("ppo", 1, engine.applied, t0 + 5 * MS)
    assert decided is not None and decided.decision.cycle == 1 and decided.decision.answers_cycle == 0
    assert (decided.engine_received_ns, decided.last_input_ns) == (t0, t0 + 5 * MS)
    cycle, reference, candidates = core.selector.given[-1]
    assert (cycle, reference, sorted(candidates)) == (0, request(engine), ["ppo", "td3"])
    assert core.deadline_ns is None and core.counts["decisions"] == 1 and core.counts["decisions_at_deadline"] == 0


def test_a_missing_agent_costs_no_wait_past_the_deadline(core, engine_cycles):
    """td3 is gone: the first cycle without it is decided at its own deadline, with ppo's candidate, and nothing
    moves that deadline; every later cycle as soon as ppo's candidate and the request are in, without waiting."""
    for engine in engine_cycles[:50]:
        t = (engine.cycle + 1) * 80 * MS
        assert core.on_engine_cycle(engine, t) is None
        deadline_ns = core.deadline_ns
        assert deadline_ns == t + DEADLINE_NS
        assert core.on_reference(engine.cycle + 1, request(engine), t + 1 * MS) is None
        assert core.on_reference(engine.cycle + 2, request(engine), t + 2 * MS) is None   # the next cycle's request
        assert core.on_candidate("sac", engine.cycle + 1, engine.applied, t + 3 * MS) is None
        decided = core.on_candidate("ppo", engine.cycle + 1, engine.applied, t + 4 * MS)
        if engine.cycle == 0:
            assert decided is None and core.deadline_ns == deadline_ns
            assert core.on_deadline(deadline_ns - 1) is None
            decided = core.on_deadline(deadline_ns)
            assert decided.last_input_ns - decided.engine_received_ns == DEADLINE_NS
        else:   # td3 is silent: the decision comes with ppo's candidate, 4 ms after the engine cycle
            assert decided is not None and decided.last_input_ns - decided.engine_received_ns == 4 * MS
        assert decided.decision.cycle == engine.cycle + 1 and core.deadline_ns is None
        assert sorted(core.selector.given[-1][2]) == ["ppo"] and sorted(decided.offered) == ["ppo"]
        assert "td3" in decided.decision.candidates and decided.decision.chosen != "td3"
        assert core.silent == {"td3"} and core.awaited() == ("ppo",)
    assert (core.counts["decisions"], core.counts["decisions_at_deadline"], core.counts["silent_td3"]) == (50, 1, 1)
    assert core.counts["candidates_from_unknown_agent_sac"] == 50 and core.counts["dropped_decisions"] == 0
    assert core.health().values["silent_agents"] == "td3" and not core.reference_silent


def test_no_agent_costs_more_than_one_deadline_in_a_row(core, engine_cycles):
    """Both agents gone: the first cycle waits for its deadline, every later one is decided with its request."""
    waits = []
    for engine in engine_cycles[:10]:
        t = engine.cycle * 80 * MS
        core.on_engine_cycle(engine, t)
        decided = core.on_reference(engine.cycle + 1, request(engine), t + 1 * MS) or core.on_deadline(
            core.deadline_ns)
        waits.append((decided.last_input_ns - t) // MS)
        assert decided.decision.chosen == FALLBACK
    assert waits == [DEADLINE_NS // MS] + [1] * 9 and core.silent == set(AGENTS)


def test_a_silent_agent_is_awaited_again_from_its_next_candidate(core, engine_cycles):
    """td3 misses cycle 1 and falls silent; its candidate for cycle 3, early, makes the decision for 3 wait for it."""
    first, second, third = engine_cycles[:3]
    core.on_engine_cycle(first, 0)
    core.on_reference(1, request(first), 1 * MS)
    core.on_candidate("ppo", 1, first.applied, 2 * MS)
    core.on_deadline(DEADLINE_NS)
    assert core.silent == {"td3"}
    core.on_engine_cycle(second, 80 * MS)
    core.on_reference(2, request(second), 81 * MS)
    core.on_candidate("td3", 3, second.applied, 82 * MS)   # for the cycle after: heard again
    assert core.silent == frozenset() and core.awaited() == AGENTS
    assert core.on_candidate("ppo", 2, second.applied, 83 * MS) is None   # waits for td3 again
    decided = core.on_deadline(80 * MS + DEADLINE_NS)                        # which never answered cycle 2
    assert sorted(decided.offered) == ["ppo"] and core.silent == {"td3"}
    core.on_engine_cycle(third, 160 * MS)
    core.on_reference(3, request(third), 161 * MS)
    decided = core.on_candidate("ppo", 3, third.applied, 162 * MS)         # td3's for 3 is in already
    assert decided is not None and sorted(decided.offered) == ["ppo", "td3"] and core.silent == frozenset()


def test_the_record_holds_what_the_decision_acted_on(core, engine_cycles):
    engine = engine_cycles[0]
    core.on_engine_cycle(engine, 0)
    core.on_reference(1, 6.5, 1 * MS)
    offered = {"ppo": engine.applied + 0.001, "td3": engine.applied - 0.001}
    core.on_candidate("td3", 1, offered["td3"], 2 * MS, answers_cycle=0)
    decided = core.on_candidate("ppo", 1, offered["ppo"], 3 * MS)
    decision, record = decided.decision, inputs_record(decided)
    assert decision.agent in AGENTS and record["offered"] == [True, True]
    assert record["predicted_costs"] == list(decision.costs) and len(decision.costs) == 2
    assert record["reference_imep_bar"] == 6.5 and record["chosen_answers_cycle"] == 0
    assert [record[f"chosen_{name}"] for name in ACTUATOR_FIELDS] == offered[decision.agent].tolist()


def test_the_record_of_a_decision_without_an_agent_has_nan_values(core, engine_cycles):
    core.selector.force = FALLBACK
    engine = engine_cycles[0]
    core.on_engine_cycle(engine, 0)
    record = inputs_record(core.on_reference(1, 6.5, 1 * MS))
    assert record["chosen_answers_cycle"] == 0
    assert all(math.isnan(record[f"chosen_{name}"]) for name in ACTUATOR_FIELDS)
    assert record["offered"] == [] and record["predicted_costs"] == []


def test_an_agent_that_comes_back_is_awaited_again_and_its_old_candidates_are_late(core, engine_cycles):
    first, second = engine_cycles[:2]
    core.on_engine_cycle(first, 0)
    core.on_reference(1, request(first), 1 * MS)
    core.on_candidate("ppo", 1, first.applied, 2 * MS)
    assert core.on_deadline(DEADLINE_NS) is not None
    assert core.on_candidate("td3", 1, first.applied, DEADLINE_NS + 1 * MS) is None     # after its cycle's decision
    assert core.on_reference(1, request(first), DEADLINE_NS + 2 * MS) is None
    assert (core.counts["late_candidates_td3"], core.counts["late_references"]) == (1, 1)
    core.on_engine_cycle(second, 80 * MS)
    core.on_reference(2, request(second), 81 * MS)
    core.on_candidate("ppo", 2, second.applied, 82 * MS)
    decided = core.on_candidate("td3", 2, second.applied, 83 * MS)
    assert decided is not None and decided.last_input_ns == 83 * MS
    assert sorted(core.selector.given[-1][2]) == ["ppo", "td3"]


def test_a_cycle_not_decided_before_the_next_arrives_is_dropped_and_old_cycles_are_ignored(core, engine_cycles):
    first, second = engine_cycles[:2]
    core.on_engine_cycle(first, 0)
    core.on_engine_cycle(second, 10 * MS)                # before cycle 0 was decided
    assert core.counts["dropped_decisions"] == 1 and core.deadline_ns == 10 * MS + DEADLINE_NS
    assert core.on_engine_cycle(first, 11 * MS) is None and core.on_engine_cycle(second, 12 * MS) is None
    assert core.counts["ignored_engine_cycles"] == 2 and core.deadline_ns == 10 * MS + DEADLINE_NS
    core.on_reference(2, request(second), 13 * MS)
    core.on_candidate("ppo", 2, second.applied, 14 * MS)
    decided = core.on_candidate("td3", 2, second.applied, 15 * MS)
    assert decided is not None and decided.decision.cycle == 2
    assert [cycle for cycle, _, _ in core.selector.given] == [1]   # cycle 0 was never decided


def test_a_forced_source_is_the_only_one_awaited(core, engine_cycles):
    first, second = engine_cycles[:2]
    core.selector.force = "td3"
    assert core.awaited() == ("td3",)
    core.on_engine_cycle(first, 0)
    core.on_reference(1, request(first), 1 * MS)
    assert core.on_candidate("td3", 1, first.applied, 2 * MS) is not None
    core.selector.force = FALLBACK
    assert core.awaited() == ()
    core.on_engine_cycle(second, 80 * MS)
    decided = core.on_reference(2, request(second), 81 * MS)
    assert decided is not None and decided.decision.chosen == FALLBACK


def test_requests_beyond_the_window_drop_the_oldest(core, engine_cycles):
    engine = engine_cycles[0]
    for cycle in range(1, WINDOW + 2):
        core.on_reference(cycle, 7.0, 0)
    core.on_engine_cycle(engine, 1 * MS)
    for agent in AGENTS:
        core.on_candidate(agent, 1, engine.applied, 2 * MS)
    assert core.deadline_ns is not None       # the request for cycle 1 was the oldest: it went, the cycle waits
    core.on_deadline(core.deadline_ns)
    assert core.selector.given[-1][1] is None


def test_health_warns_while_no_agent_drives_and_counts_the_switch_to_the_fallback(core, engine_cycles):
    assert core.health().level == OK and core.health().message == "waiting for engine cycles"
    core.selector.force = FALLBACK
    switched = []
    for engine in engine_cycles[:3]:
        core.on_engine_cycle(engine, engine.cycle * 80 * MS)
        switched.append(core.on_reference(engine.cycle + 1, request(engine), engine.cycle * 80 * MS + 1).
                        switched_to_fallback)
    assert switched == [True, False, False]
    health = core.health()
    assert health.level == WARN and health.message.startswith("cycle 3: fallback")
    assert health.values["cycles_fallback"] == 3 and health.values["force"] == FALLBACK
    assert health.values["last_cycle"] == 3


@pytest.mark.parametrize("deadline_s", [0.0, -0.04, float("nan"), float("inf")])
def test_the_deadline_must_be_a_positive_time(plant, deadline_s):
    with pytest.raises(ValueError, match="deadline_s=.* must be a positive number of seconds"):
        SelectorCore(Selector(SelectorConfig(agents=AGENTS), plant, load_fallback_map()), deadline_s)


def test_a_missing_request_costs_one_deadline_and_a_late_one_makes_it_awaited_again(core, engine_cycles):
    """The reference is gone after cycle 1: the decision for 2 waits for its deadline and repeats the last request,
    the next ones come as soon as the candidates are in; a request (late, for a decided cycle) ends that."""
    t = 0
    for engine in engine_cycles[:4]:
        t = engine.cycle * 80 * MS
        core.on_engine_cycle(engine, t)
        if engine.cycle == 0:
            core.on_reference(1, 6.5, t + 1 * MS)
        core.on_candidate("td3", engine.cycle + 1, engine.applied, t + 2 * MS)
        decided = core.on_candidate("ppo", engine.cycle + 1, engine.applied, t + 3 * MS)
        if engine.cycle == 1:   # no request for cycle 2: decided at the deadline, with the one for cycle 1 repeated
            assert decided is None and core.reference_silent is False
            decided = core.on_deadline(core.deadline_ns)
            assert decided.last_input_ns - t == DEADLINE_NS and core.reference_silent
        assert decided is not None and decided.decision.reference_bar == 6.5
    assert core.counts["silent_reference"] == 1 and core.counts["decisions_at_deadline"] == 1
    core.on_reference(3, 7.0, t + 4 * MS)   # for a cycle decided already: late, but the reference is back
    assert core.counts["late_references"] == 1 and not core.reference_silent
    assert core.health().values["reference_silent"] is False


def test_the_observer_steps_when_the_engine_cycle_arrives_and_decides_as_if_it_stepped_in_the_decision(
        plant, engine_cycles):
    """The GRU observer takes cycle k on its arrival, while the agents compute, so the decision does not wait for
    it; the decisions are those of a selector that steps it inside the decision (Selector.decide alone)."""
    core = SelectorCore(Selector(SelectorConfig(agents=AGENTS), plant, load_fallback_map()), DEADLINE_S)
    alone = Selector(SelectorConfig(agents=AGENTS), plant, load_fallback_map())
    for engine in engine_cycles[:30]:
        t = (engine.cycle + 1) * 80 * MS
        hidden_before = core.selector.observer.hidden.copy()
        assert core.on_engine_cycle(engine, t) is None
        if engine.cycle > 0:   # stepped already: the state has moved on before any candidate came
            assert not np.array_equal(core.selector.observer.hidden, hidden_before)
        offers = {"ppo": engine.applied, "td3": engine.applied * 1.01}
        core.on_reference(engine.cycle + 1, request(engine), t + MS)
        core.on_candidate("td3", engine.cycle + 1, offers["td3"], t + 2 * MS)
        decided = core.on_candidate("ppo", engine.cycle + 1, offers["ppo"], t + 3 * MS)
        expected = alone.decide(engine, request(engine), offers)
        np.testing.assert_array_equal(decided.decision.actuation, expected.actuation)
        np.testing.assert_array_equal(decided.decision.predicted, expected.predicted)
        assert decided.decision.chosen == expected.chosen
