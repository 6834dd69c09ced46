"""The selector core: the arbitration by predicted cost, the order rule, rejections that fall through to the next candidate or the fallback within
the same cycle, force, the shield on every output, stale input, holding without a request, reasons filled."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from h2df_agent.fallback_map import load_fallback_map
from h2df_agent.objective import Objective
from h2df_agent.observation import GruObserver
from h2df_agent.selector import (FALLBACK, HOLD, NEAR_LIMIT, SELECTOR_OBJECTIVE, STEADY, TRANSIENT, Decision,
                                 EngineInput, Selector, SelectorConfig, operating_state, refinement_moves)
from h2df_agent.shield import bound_and_rate_limit
from h2df_common import signals
from h2df_common.msgtypes import message_class
from h2df_plant.gru import load_plant
from h2df_plant.plant_core import GruPlantSimulation
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

Actuation = message_class("h2df_msgs/msg/Actuation")
STEP = signals.ACTUATOR_MAX_STEP
CONFIG = SelectorConfig(agents=("ppo", "td3"), arbitration="operating_state", steady_order=("ppo", "td3"),
                        transient_order=("td3", "ppo"), near_limit_order=("ppo", "td3"), refine=False)
"""Orders by operating state, fixed here, and no refinement, so that the cascade's mechanics are tested apart from
the arbitration and the refinement."""
PREDICTED_COST = SelectorConfig(agents=("ppo", "td3"))
"""The default arbitration and refinement over two agents."""


@pytest.fixture(scope="module")
def plant(plant_dir):
    return load_plant(plant_dir)


@pytest.fixture(scope="module")
def fallback():
    return load_fallback_map()


@pytest.fixture(scope="module")
def engine(plant):
    """Cycle 0 of the GRU surrogate settled at the base calibration (about 6.5 bar), as the plant node starts."""
    record = GruPlantSimulation(plant).advance(None)
    return EngineInput(cycle=0, outputs=record.outputs, applied=record.applied)


@pytest.fixture
def selector(plant, fallback):
    return Selector(CONFIG, plant, fallback)


def steady_request(engine: EngineInput) -> float:
    """A request the engine already meets: no transient."""
    return float(engine.outputs[0])


def near(engine: EngineInput, u: np.ndarray) -> np.ndarray:
    """A candidate half a rate-limit step from the applied actuation: inside every bound and limit."""
    return engine.applied + 0.5 * STEP * np.sign(u)


@pytest.mark.parametrize(("outputs", "held", "reference_next", "reference_now", "state"), [
    ([6.5, 500.0, 0.3, 4.0], [6.5, 500.0, 0.3, 4.0], 6.5, 6.5, STEADY),
    ([6.5, 500.0, 0.3, 4.0], [6.5, 500.0, 0.3, 4.0], 6.6, 6.5, STEADY),        # a slow ramp
    ([6.5, 500.0, 0.3, 4.0], [6.5, 500.0, 0.3, 4.0], 7.5, 6.5, TRANSIENT),     # a step in the request
    ([5.5, 500.0, 0.3, 4.0], [5.6, 500.0, 0.3, 4.0], 6.5, 6.5, TRANSIENT),     # the request not met
    ([6.5, 1150.0, 0.3, 4.0], [6.5, 900.0, 0.3, 4.0], 7.5, 6.5, NEAR_LIMIT),   # measured NOx near its soft limit
    ([6.5, 500.0, 0.3, 4.0], [6.5, 500.0, 0.3, 11.5], 6.5, 6.5, NEAR_LIMIT),   # predicted MPRR near its soft limit
    ([6.5, 500.0, 0.3, 4.0], [np.nan] * 4, 6.5, 6.5, STEADY),                  # no prediction
])
def test_operating_state_rule(outputs, held, reference_next, reference_now, state):
    config = SelectorConfig(transient_step_bar=0.2, transient_error_bar=0.6, near_limit_fraction=0.9)
    assert operating_state(config, np.array(outputs), np.array(held), reference_next, reference_now) == state


def test_each_state_orders_its_agents_then_the_rest():
    config = SelectorConfig(agents=("ppo", "td3", "mpc"), steady_order=("mpc",), transient_order=("td3",),
                            near_limit_order=("ppo", "td3", "mpc"))
    assert config.order(STEADY) == ("mpc", "ppo", "td3")
    assert config.order(TRANSIENT) == ("td3", "ppo", "mpc")
    assert config.order(NEAR_LIMIT) == ("ppo", "td3", "mpc")


@pytest.mark.parametrize(("agents", "orders"), [
    (("ppo", "td3"), {STEADY: ("ppo", "td3"), TRANSIENT: ("td3", "ppo"), NEAR_LIMIT: ("ppo", "td3")}),
    (("td3",), {STEADY: ("td3",), TRANSIENT: ("td3",), NEAR_LIMIT: ("td3",)}),
    (("mpc", "ppo"), {STEADY: ("ppo", "mpc"), TRANSIENT: ("ppo", "mpc"), NEAR_LIMIT: ("ppo", "mpc")}),
    ((), {STEADY: (), TRANSIENT: (), NEAR_LIMIT: ()}),
])
def test_orders_not_given_are_the_measured_ones_cut_to_the_agents(agents, orders):
    config = SelectorConfig(agents=agents)
    assert {state: config.order(state) for state in orders} == orders


@pytest.mark.parametrize(("change", "message"), [
    ({"agents": ("ppo", "ppo")}, "names an agent twice"),
    ({"agents": ("ppo", "fallback")}, "may not be called fallback"),
    ({"steady_order": "ppo"}, "must be a list of agent names"),
    ({"steady_order": ("ppo", "tdd3")}, r"steady_order names tdd3, which is not among the agents \[ppo, td3\]: "
                                        r"name configured agents only, or add it to agents"),
    ({"agents": ("ppo",)}, r"steady_order names td3, which is not among the agents \[ppo\]"),   # given orders stay
    ({"margin": 1.0}, r"margin must be in \[0, 1\)"),
    ({"transient_error_bar": 0.0}, "transient_error_bar must be a positive number"),
    ({"near_limit_fraction": float("nan")}, "near_limit_fraction must be a positive number"),
    ({"refine_actuators": ("doi_main", "doi_h3")}, "refine_actuators names doi_h3; the actuators are doi_main, "),
    ({"refine_actuators": "doi_h2"}, "refine_actuators must be a list of distinct actuator names, got 'doi_h2'"),
    ({"refine_actuators": ("doi_h2", "doi_h2")}, "refine_actuators must be a list of distinct actuator names"),
    ({"refine_steps": (0.5, 0.0)}, r"refine_steps must be positive numbers \(rate limits\), got \[0.5, 0.0\]"),
    ({"disturbance_cycles": 0.5}, "disturbance_cycles must be at least 1 cycle"),
    ({"offset_horizon_cycles": 0.0}, "offset_horizon_cycles must be at least 1 cycle"),
    ({"offset_error_bar": -0.1}, "offset_error_bar must be a positive number"),
    ({"offset_actuators": ("doi_h2", "spark")}, "offset_actuators names spark; the actuators are doi_main, "),
    ({"variability_z": -1.0}, "variability_z must be a number of standard deviations, 0 or more, got -1.0"),
    ({"variability_cycles": 0.5}, "variability_cycles must be at least 1 cycle"),
])
def test_bad_configurations_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(CONFIG, **change)


def test_the_leader_passes_and_the_decision_explains_it(selector, engine):
    candidate = near(engine, np.ones(4))
    decision = selector.decide(engine, steady_request(engine), {"ppo": candidate, "td3": engine.applied})
    assert (decision.cycle, decision.answers_cycle) == (1, 0)
    assert (decision.source, decision.chosen, decision.agent, decision.leader) == (Actuation.SOURCE_AGENT, "ppo",
                                                                                   "ppo", "ppo")
    assert decision.operating_state == STEADY
    assert decision.candidates == ("ppo", "td3") and decision.rejections == ("", "")
    assert decision.reason == "ppo passed"
    np.testing.assert_allclose(decision.actuation, candidate)
    assert decision.shield_flags == 0 and decision.interventions == 0
    expected = GruObserver(selector.observer.plant)
    expected.resync(engine.applied[None], engine.outputs[:1])
    np.testing.assert_allclose(decision.predicted, expected.predict(candidate[None])[0])


@pytest.mark.parametrize(("leader", "why", "flag"), [
    (np.full(4, np.nan), "non-finite", Actuation.SHIELD_NON_FINITE),
    (np.array([0.3, 900.0, np.inf, 3.0]), "non-finite", Actuation.SHIELD_NON_FINITE),
    (None, "late", Actuation.SHIELD_LATE),
])
def test_a_rejected_leader_falls_through_to_the_next_agent_in_the_same_cycle(selector, engine, leader, why, flag):
    candidates = {"td3": engine.applied} if leader is None else {"ppo": leader, "td3": engine.applied}
    decision = selector.decide(engine, steady_request(engine), candidates)
    assert decision.chosen == "td3" and decision.leader == "ppo"
    assert decision.rejections == (why, "")
    assert decision.reason == f"ppo {why}; td3 passed"
    assert decision.shield_flags == flag and decision.interventions == 1


def predicted_imep(selector: Selector, engine: EngineInput, actuation: np.ndarray) -> float:
    """The one-step IMEP a fresh selector predicts at its first decision (the observer resynced from ``engine``)."""
    observer = GruObserver(selector.observer.plant)
    observer.resync(engine.applied[None], engine.outputs[:1])
    return float(observer.predict(actuation[None])[0, 0])


def test_a_predicted_violation_falls_through(plant, fallback, engine):
    more, less = near(engine, np.ones(4)), near(engine, -np.ones(4))
    imep_more, imep_less = (predicted_imep(Selector(CONFIG, plant, fallback), engine, u) for u in (more, less))
    assert imep_more > imep_less
    ceiling = (imep_more + imep_less) / 2   # between the two: the first is predicted above it, the second not
    selector = Selector(dataclasses.replace(CONFIG, margin=1.0 - ceiling / signals.output("imep").hard_limit),
                        plant, fallback)
    decision = selector.decide(engine, steady_request(engine), {"ppo": more, "td3": less})
    assert decision.chosen == "td3"
    assert decision.rejections[0].startswith("predicted imep") and decision.rejections[1] == ""
    assert decision.reason.startswith("ppo predicted imep") and decision.reason.endswith("td3 passed")
    assert decision.shield_flags == Actuation.SHIELD_PREDICTED_VIOLATION
    assert decision.predicted[0] <= ceiling


def test_no_candidate_passing_applies_the_fallback_shielded(selector, engine, fallback):
    request = 8.5   # a step up: transient, td3 leads
    decision = selector.decide(engine, request, {"ppo": np.full(4, np.nan)})
    assert decision.source == Actuation.SOURCE_FALLBACK and decision.chosen == FALLBACK
    assert (decision.operating_state, decision.leader) == (TRANSIENT, "td3")
    assert decision.rejections == ("late", "non-finite")
    assert decision.reason == "td3 late; ppo non-finite; fallback"
    wanted = fallback.actuation(request)
    np.testing.assert_allclose(decision.actuation, signals.limit_rate(wanted, engine.applied))
    assert decision.shield_flags & Actuation.SHIELD_RATE_LIMITED
    assert decision.interventions == 3   # two rejections and the rate limit


def test_the_fallback_is_applied_even_when_predicted_to_violate(plant, fallback, engine):
    selector = Selector(dataclasses.replace(CONFIG, margin=0.9), plant, fallback)   # nothing can pass 10 % of a limit
    decision = selector.decide(engine, steady_request(engine), {"ppo": engine.applied, "td3": engine.applied})
    assert decision.chosen == FALLBACK
    assert decision.shield_flags & Actuation.SHIELD_PREDICTED_VIOLATION
    assert "applied anyway (the safe map)" in decision.reason


def test_without_agents_the_fallback_drives(plant, fallback, engine):
    selector = Selector(SelectorConfig(agents=()), plant, fallback)
    decision = selector.decide(engine, steady_request(engine), {"ppo": engine.applied})
    assert (decision.chosen, decision.leader, decision.candidates) == (FALLBACK, FALLBACK, ())
    assert decision.reason == "no agents configured: fallback"


def test_force_overrides_the_order_but_not_the_checks(selector, engine):
    good = {"ppo": near(engine, np.ones(4)), "td3": engine.applied}
    selector.force = "td3"
    decision = selector.decide(engine, steady_request(engine), good)
    assert (decision.chosen, decision.candidates, decision.reason) == ("td3", ("td3",), "forced: td3 passed")
    assert decision.shield_flags == Actuation.SHIELD_FORCED

    failing = selector.decide(dataclasses.replace(engine, cycle=1), steady_request(engine),
                              {"ppo": engine.applied, "td3": np.full(4, np.nan)})
    assert failing.chosen == FALLBACK and failing.reason == "forced: td3 non-finite; fallback"
    both = Actuation.SHIELD_FORCED | Actuation.SHIELD_NON_FINITE
    assert failing.shield_flags & both == both

    selector.force = "fallback"
    forced = selector.decide(dataclasses.replace(engine, cycle=2), steady_request(engine), good)
    assert (forced.chosen, forced.leader, forced.reason) == (FALLBACK, FALLBACK, "forced: fallback")
    assert forced.shield_flags & Actuation.SHIELD_FORCED

    selector.force = ""
    assert selector.decide(dataclasses.replace(engine, cycle=3), steady_request(engine), good).chosen == "ppo"
    with pytest.raises(ValueError, match="force='mpc' is neither a configured agent"):
        selector.force = "mpc"


@pytest.mark.parametrize(("change", "why"), [
    ({"stale": True}, "stale"),
    ({"outputs": np.array([np.nan, 500.0, 0.3, 4.0])}, "non-finite"),
    ({"applied": np.array([0.3, np.inf, -2.0, 3.0])}, "non-finite"),
])
def test_a_stale_or_invalid_engine_cycle_applies_the_fallback(selector, engine, fallback, change, why):
    first = selector.decide(engine, 6.5, {"ppo": engine.applied, "td3": engine.applied})
    bad = dataclasses.replace(engine, cycle=1, **change)
    decision = selector.decide(bad, 8.5, {"ppo": engine.applied, "td3": engine.applied})
    assert decision.chosen == FALLBACK and decision.reason == f"engine cycle 1 {why}: fallback"
    assert decision.shield_flags & Actuation.SHIELD_STALE_INPUT
    assert np.isnan(decision.predicted).all()
    np.testing.assert_allclose(decision.actuation, signals.limit_rate(fallback.actuation(8.5), first.actuation))


def test_without_any_request_the_last_actuation_is_held(selector, engine):
    decision = selector.decide(engine, None, {"ppo": engine.applied})
    assert (decision.source, decision.chosen) == (Actuation.SOURCE_HOLD, HOLD)
    assert decision.reason == "no load request yet: hold"
    np.testing.assert_array_equal(decision.actuation, engine.applied)
    # Once a request came, a missing one repeats it.
    selector.decide(dataclasses.replace(engine, cycle=1), 6.0, {})
    again = selector.decide(dataclasses.replace(engine, cycle=2), float("nan"), {})
    assert again.chosen == FALLBACK and again.reference_bar == 6.0


def test_the_observer_resynchronises_after_a_gap(plant, fallback, engine):
    candidates = {"ppo": engine.applied, "td3": engine.applied}
    followed = Selector(CONFIG, plant, fallback)
    for k in range(5):
        followed.decide(dataclasses.replace(engine, cycle=k), 6.5, candidates)
    after_gap = followed.decide(dataclasses.replace(engine, cycle=20), 6.5, candidates)
    fresh = Selector(CONFIG, plant, fallback).decide(dataclasses.replace(engine, cycle=20), 6.5, candidates)
    np.testing.assert_allclose(after_gap.predicted, fresh.predicted)


actuations = arrays(float, 4, elements=st.one_of(st.floats(-1e4, 1e4), st.just(np.nan), st.just(np.inf)))


@settings(max_examples=200, deadline=None)
@given(ppo=actuations, td3=actuations, start=arrays(float, 4, elements=st.floats(0.0, 1.0)),
       request=st.floats(0.0, 15.0), stale=st.booleans())
def test_every_decision_is_finite_inside_the_bounds_and_rate_limits(plant, fallback, engine, ppo, td3, start,
                                                                    request, stale):
    applied = signals.ACTUATOR_LOWER + start * (signals.ACTUATOR_UPPER - signals.ACTUATOR_LOWER)
    selector = Selector(PREDICTED_COST, plant, fallback)   # the default: predicted cost, refined
    decision = selector.decide(EngineInput(0, engine.outputs, applied), request, {"ppo": ppo, "td3": td3})
    for previous, decision in ((applied, decision), (decision.actuation, selector.decide(
            EngineInput(1, engine.outputs, decision.actuation, stale=stale), request, {"ppo": td3, "td3": ppo}))):
        u = decision.actuation
        assert np.isfinite(u).all()
        assert np.all((u >= signals.ACTUATOR_LOWER) & (u <= signals.ACTUATOR_UPPER))
        assert np.all(np.abs(u - previous) <= STEP * (1 + 1e-12))
        assert decision.reason and len(decision.rejections) == len(decision.candidates)


def test_p2m_is_kept_within_the_data_the_model_was_fitted_on(plant, fallback, engine):
    # the agents walk P2M down in long holds; under the least P2M of the shipped plant's data (695 us) its
    # predictions are extrapolations (docs/control.md), so the selector's bounds stop it there
    least_p2m = plant.fitted_input_range[0][1]
    assert 690.0 < least_p2m < 700.0 and signals.ACTUATOR_LOWER[1] == 430.0
    applied = engine.applied.copy()
    applied[1] = least_p2m + 0.5
    asked = applied - np.array([0.0, 1.5, 0.0, 0.0])                # P2M a microsecond under the data
    config = SelectorConfig(agents=("ppo",), refine=False)
    decision = Selector(config, plant, fallback).decide(EngineInput(0, engine.outputs, applied), steady_request(engine),
                                                        {"ppo": asked})
    assert decision.chosen == "ppo" and decision.actuation[1] == least_p2m
    assert decision.shield_flags & Actuation.SHIELD_CLIPPED_BOUNDS
    np.testing.assert_array_equal(decision.actuation[[0, 2, 3]], asked[[0, 2, 3]])
    unbounded = Selector(dataclasses.replace(config, in_model_range=()), plant, fallback)
    decision = unbounded.decide(EngineInput(0, engine.outputs, applied), steady_request(engine), {"ppo": asked})
    np.testing.assert_array_equal(decision.actuation, asked)
    # an engine running under the range (a bench's own calibration) is brought into it at the rate limit
    applied[1] = 600.0
    decision = Selector(config, plant, fallback).decide(EngineInput(0, engine.outputs, applied), steady_request(engine),
                                                        {"ppo": applied})
    assert decision.actuation[1] == pytest.approx(600.0 + STEP[1])


def cheapest_passing(decision: Decision) -> str:
    """The agent with the lowest predicted cost among those the decision did not reject."""
    passing = {name: cost for name, cost, why in zip(decision.candidates, decision.costs, decision.rejections)
               if not why}
    return min(passing, key=passing.get)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(steps=arrays(np.float64, (3, 4), elements=st.floats(-1.0, 1.0)), request_bar=st.floats(3.0, 9.0))
def test_the_cheapest_candidate_that_passes_the_shield_is_applied(plant, fallback, engine, steps, request_bar):
    selector = Selector(SelectorConfig(agents=("ppo", "td3", "mpc")), plant, fallback)
    candidates = dict(zip(("ppo", "td3", "mpc"), engine.applied + steps * STEP))
    decision = selector.decide(engine, request_bar, candidates)
    assert decision.source == Actuation.SOURCE_AGENT and decision.chosen == cheapest_passing(decision)
    assert list(decision.costs) == sorted(decision.costs)          # tried cheapest first
    assert decision.leader == decision.candidates[0]


def test_predicted_costs_rank_the_agents_and_explain_the_choice(plant, fallback, engine):
    selector = Selector(PREDICTED_COST, plant, fallback)
    request = float(engine.outputs[0]) + 1.0    # more load: the candidate with more fuel tracks better
    more, less = near(engine, np.ones(4)), near(engine, -np.ones(4))
    decision = selector.decide(engine, request, {"ppo": less, "td3": more})
    assert decision.candidates == ("td3", "ppo") and decision.chosen == "td3"
    assert decision.costs[0] < decision.costs[1]
    observer = GruObserver(plant)
    observer.resync(engine.applied[None], engine.outputs[:1])
    predicted = np.concatenate([observer.predict(more[None]), observer.predict(less[None])])
    terms = Objective(SELECTOR_OBJECTIVE)(np.full(2, request), predicted, np.array([more, less]), engine.applied[None])
    np.testing.assert_allclose(decision.costs, terms["staging"] - terms.total, rtol=1e-9)


def test_a_cheaper_candidate_predicted_to_violate_is_still_rejected(plant, fallback, engine):
    more, less = near(engine, np.ones(4)), near(engine, -np.ones(4))
    imep_more, imep_less = (predicted_imep(Selector(CONFIG, plant, fallback), engine, u) for u in (more, less))
    ceiling = (imep_more + imep_less) / 2
    margin = 1.0 - ceiling / signals.output("imep").hard_limit
    selector = Selector(SelectorConfig(margin=margin), plant, fallback)
    decision = selector.decide(engine, float(engine.outputs[0]) + 2.0, {"ppo": less, "td3": more})
    assert decision.candidates[0] == "td3" and decision.rejections[0].startswith("predicted imep")
    assert decision.chosen == "ppo" and decision.shield_flags == Actuation.SHIELD_PREDICTED_VIOLATION
    assert decision.costs[0] < decision.costs[1]     # the cheaper one, refused all the same


def test_an_agent_without_a_finite_candidate_is_ranked_last(plant, fallback, engine):
    selector = Selector(PREDICTED_COST, plant, fallback)
    decision = selector.decide(engine, steady_request(engine), {"ppo": np.full(4, np.nan), "td3": engine.applied})
    assert decision.candidates == ("td3", "ppo") and decision.chosen == "td3"
    assert np.isfinite(decision.costs[0]) and np.isnan(decision.costs[1])


def refinement_costs(plant, engine: EngineInput, chosen: np.ndarray, request: float) -> tuple[np.ndarray, np.ndarray,
                                                                                              np.ndarray]:
    """Every actuation the refinement of ``chosen`` tries at a fresh selector's first decision (the candidate first,
    then its neighbours, shielded), their one-step predictions and their costs, computed here from the definition:
    the selector's cost (the reward with SELECTOR_OBJECTIVE's weights, without the staging bonus), the change
    measured from ``chosen``."""
    moves = refinement_moves(SelectorConfig())
    tried = np.vstack([chosen, bound_and_rate_limit(chosen + moves, engine.applied).actuation])
    observer = GruObserver(plant)
    observer.resync(engine.applied[None], engine.outputs[:1])
    predicted = np.concatenate([observer.predict(u[None]) for u in tried])
    terms = Objective(SELECTOR_OBJECTIVE)(np.full(len(tried), request), predicted, tried, chosen[None])
    return tried, predicted, terms["staging"] - terms.total


def test_the_refinement_moves_the_load_injectors_each_alone_and_together_by_each_step_up_and_down():
    moves = refinement_moves(SelectorConfig(refine_actuators=("doi_main", "doi_h2"), refine_steps=(0.5, 2.0)))
    in_steps = moves / STEP
    assert in_steps.shape == (12, 4) and not in_steps[:, [1, 2]].any()          # the timings are not moved
    assert sorted(map(tuple, in_steps)) == sorted(
        {(s, 0, 0, 0) for s in (0.5, -0.5, 2, -2)} | {(0, 0, 0, s) for s in (0.5, -0.5, 2, -2)}
        | {(s, 0, 0, s) for s in (0.5, -0.5, 2, -2)})
    assert refinement_moves(SelectorConfig(refine=False)).shape == (0, 4)


def test_a_request_not_met_is_refined_to_the_cheapest_neighbour_of_the_agents_candidate(plant, fallback, engine):
    request = float(engine.outputs[0]) + 0.5           # the agent holds, the request wants more load
    decision = Selector(PREDICTED_COST, plant, fallback).decide(engine, request, {"ppo": engine.applied,
                                                                                     "td3": engine.applied})
    tried, predicted, cost = refinement_costs(plant, engine, engine.applied, request)
    cheapest = int(np.argmin(cost))
    assert cheapest != 0 and cost[cheapest] < cost[0]  # some neighbour is predicted to track better
    np.testing.assert_allclose(decision.actuation, tried[cheapest], rtol=1e-12)
    np.testing.assert_allclose(decision.predicted, predicted[cheapest], rtol=1e-9)
    assert decision.predicted[0] > predicted[0, 0]     # more load than holding
    assert decision.source == Actuation.SOURCE_AGENT and "refined by" in decision.reason
    assert np.all(np.abs(decision.actuation - engine.applied) <= STEP * (1 + 1e-12))


def test_a_request_already_met_keeps_the_agents_candidate(plant, fallback, engine):
    decision = Selector(PREDICTED_COST, plant, fallback).decide(engine, steady_request(engine),
                                                                  {"ppo": engine.applied, "td3": engine.applied})
    _, _, cost = refinement_costs(plant, engine, engine.applied, steady_request(engine))
    assert np.argmin(cost) == 0                       # nothing is predicted to do better than holding
    np.testing.assert_array_equal(decision.actuation, engine.applied)
    assert decision.reason == "ppo passed"


def test_a_cheaper_neighbour_predicted_to_violate_is_not_applied(plant, fallback, engine):
    request = float(engine.outputs[0]) + 2.0
    tried, predicted, cost = refinement_costs(plant, engine, engine.applied, request)
    ceiling = (predicted[0, 0] + predicted[np.argmin(cost), 0]) / 2      # between holding and the cheapest
    margin = 1.0 - ceiling / signals.output("imep").hard_limit
    decision = Selector(SelectorConfig(margin=margin), plant, fallback).decide(
        engine, request, {"ppo": engine.applied, "td3": engine.applied})
    passing = predicted[:, 0] <= ceiling
    assert decision.predicted[0] <= ceiling
    np.testing.assert_allclose(decision.actuation, tried[passing][np.argmin(cost[passing])], rtol=1e-12)


def test_a_forced_agent_is_applied_unrefined(plant, fallback, engine):
    selector = Selector(PREDICTED_COST, plant, fallback)
    selector.force = "td3"
    decision = selector.decide(engine, float(engine.outputs[0]) + 0.5, {"ppo": engine.applied, "td3": engine.applied})
    np.testing.assert_array_equal(decision.actuation, engine.applied)
    assert decision.chosen == "td3" and "refined" not in decision.reason


def hold_against_a_lower_request(plant, fallback, config: SelectorConfig, cycles: int):
    """A closed loop on the GRU surrogate, settled at the base calibration, for a request 0.3 bar below it, held:
    PPO offers to hold the actuation, TD3 half a rate limit less diesel. Each cycle's decision and the tracking
    error (IMEP minus request) after ``cycles``."""
    simulation = GruPlantSimulation(plant)
    record = simulation.advance(None)
    request = float(record.outputs[0]) - 0.3
    selector = Selector(config, plant, fallback)
    decisions = []
    for _ in range(cycles):
        engine = EngineInput(cycle=record.cycle, outputs=record.outputs, applied=record.applied)
        less_diesel = record.applied - 0.5 * STEP * np.array([1.0, 0.0, 0.0, 0.0])
        decisions.append(selector.decide(engine, request, {"ppo": record.applied, "td3": less_diesel}))
        record = simulation.advance(decisions[-1].actuation)
    return decisions, float(record.outputs[0]) - request


def test_a_held_offset_is_removed_by_moves_a_one_cycle_cost_would_not_pay_for(plant, fallback):
    # each move gains a little tracking in its cycle and costs its change once; charged in full against one
    # cycle's gain, holding is cheaper every cycle and the offset stays
    config = SelectorConfig(agents=("ppo", "td3"), refine=False)
    decisions, error_bar = hold_against_a_lower_request(plant, fallback, config, 60)
    assert abs(error_bar) < 0.05
    moved = [d for d in decisions if d.chosen == "td3"]
    assert moved and all("offset -0." in d.reason and "bar held: doi_main, p2m, soi_main changes charged 1/3"
                         in d.reason for d in moved)
    assert "offset" not in decisions[0].reason      # the offset has to persist first
    decisions, error_bar = hold_against_a_lower_request(
        plant, fallback, dataclasses.replace(config, offset_horizon_cycles=1.0), 60)
    assert error_bar > 0.29 and {d.chosen for d in decisions} == {"ppo"}



def hold_with_scattered_mprr(plant, fallback, configs: dict[str, SelectorConfig], cycles: int, spread: float):
    """The GRU surrogate at the base calibration, held (PPO offers the applied actuation), its MPRR measured times
    a log-normal factor of standard deviation ``spread`` each cycle (seeded), as an engine's cycle-to-cycle
    variability; one selector per config decides on the same cycles. The selectors and their last decisions."""
    rng = np.random.default_rng(5)
    simulation = GruPlantSimulation(plant)
    record = simulation.advance(None)
    selectors = {name: Selector(config, plant, fallback) for name, config in configs.items()}
    for _ in range(cycles):
        measured = record.outputs * np.array([1.0, 1.0, 1.0, np.exp(spread * rng.standard_normal())])
        engine = EngineInput(cycle=record.cycle, outputs=measured, applied=record.applied)
        decisions = {name: selector.decide(engine, float(record.outputs[0]), {"ppo": record.applied})
                     for name, selector in selectors.items()}
        record = simulation.advance(decisions["applied"].actuation)
    return selectors, decisions


def test_the_measured_variability_tightens_the_limit_check(plant, fallback):
    config = SelectorConfig(agents=("ppo",), refine=False)
    selectors, decisions = hold_with_scattered_mprr(plant, fallback, {
        "applied": config, "no variability": dataclasses.replace(config, variability_z=0.0),
        "five deviations": dataclasses.replace(config, variability_z=5.0)}, cycles=400, spread=0.3)
    applied = selectors["applied"]
    assert applied.variability[3] == pytest.approx(0.3, abs=0.05)      # MPRR's spread, measured
    assert np.all(applied.variability[:3] < 1e-4)                       # the model is exact on the others
    ceiling = (1.0 - config.margin) * signals.OUTPUT_HARD_LIMITS
    np.testing.assert_allclose(applied.limit[:3], ceiling[:3])
    # the mean of a log-normal scatter lies above its median, the model's prediction: a disturbance of about
    # 4.6 x (exp(0.3^2 / 2) - 1) = 0.2 bar/deg, which the limit subtracts
    assert applied.disturbance[3] == pytest.approx(0.2, abs=0.15)
    assert applied.limit[3] == pytest.approx(15.0 * np.exp(-config.variability_z * applied.variability[3])
                                             - applied.disturbance[3])
    np.testing.assert_allclose(selectors["no variability"].limit, ceiling)
    # the held actuation's MPRR, about 4.6 bar/deg, passes the default three deviations (6.1) and not five (3.3)
    assert decisions["applied"].reason == decisions["no variability"].reason == "ppo passed"
    five = decisions["five deviations"]
    limit = selectors["five deviations"].limit[3]
    assert five.chosen == FALLBACK and five.predicted[3] > limit
    assert five.rejections[0].startswith("predicted mprr") and f"> {limit:.4g} bar_per_deg" in five.rejections[0]


def test_an_imep_error_at_low_load_leaves_a_mid_load_request_passable(plant, fallback):
    # The GRU surrogate as the engine, measured 1.2 bar under itself below 4.5 bar (as the virtual engine at 1.5 to
    # 2 bar against the shipped model), driven by a candidate with the fallback map's actuation for each request:
    # 2 bar for 300 cycles (the surrogate gives 3.75, measured 2.55), then 6 bar. As a ratio, that error (-0.39 in
    # logarithm, then none) spread IMEP's measured variability to 0.18, which cut its limit to 5.8 bar: every
    # candidate at 6 bar was rejected (85 of the 150 cycles on the fallback map). In bar the spread is the error's,
    # and 6 bar passes.
    selector = Selector(SelectorConfig(agents=("ppo",), refine=False), plant, fallback)
    simulation = GruPlantSimulation(plant)
    record = simulation.advance(None)
    chosen = []
    for request in [2.0] * 300 + [6.0] * 150:
        measured = record.outputs - np.array([1.2 if record.outputs[0] < 4.5 else 0.0, 0.0, 0.0, 0.0])
        engine = EngineInput(cycle=record.cycle, outputs=measured, applied=record.applied)
        decision = selector.decide(engine, request, {"ppo": fallback.actuation(request)})
        chosen.append(decision.chosen)
        record = simulation.advance(decision.actuation)
    assert 0.4 < selector.variability[0] < 0.7   # bar: the error's step from -1.2 to 0 in the 200-cycle mean
    assert selector.limit[0] > 8.0
    assert chosen[300:].count(FALLBACK) == 0 and abs(record.outputs[0] - 6.0) < 0.2


def test_a_decision_prepared_input_by_input_is_the_decision_made_at_once(plant, fallback):
    # the node weighs each input as it arrives (Selector.prepare) and decides when the last is in; validation
    # decides from scratch. On a closed loop with a moving request, scattered MPRR (the variability and the
    # disturbance at work), candidates in any order, a non-finite one, one replaced after it was weighed, a force
    # set in between and a request fallen silent (the last one stands in), both give the same decision every cycle,
    # field by field.
    rng = np.random.default_rng(11)
    simulation = GruPlantSimulation(plant)
    record = simulation.advance(None)
    prepared, at_once = Selector(PREDICTED_COST, plant, fallback), Selector(PREDICTED_COST, plant, fallback)
    sources = set()
    for k in range(150):
        measured = record.outputs * np.array([1.0, 1.0, 1.0, np.exp(0.2 * rng.standard_normal())])
        request = 6.5 + 2.0 * np.sin(k / 15.0)
        candidates = {name: record.applied + rng.uniform(-1.5, 1.5, 4) * STEP for name in ("ppo", "td3")}
        if k % 17 == 0:
            candidates["td3"] = np.full(4, np.nan)
        silent = k % 11 == 3
        request_now = None if silent else request
        engine = EngineInput(cycle=record.cycle, outputs=measured, applied=record.applied)
        prepared.prepare(engine, None, {}, request_awaited=not silent)
        first = "ppo" if k % 2 else "td3"
        if k % 13 == 0:   # a candidate weighed, then replaced by a newer one of the same agent
            prepared.prepare(engine, request_now, {first: candidates[first] + STEP}, request_awaited=not silent)
        prepared.prepare(engine, request_now, {first: candidates[first]}, request_awaited=not silent)
        force = "td3" if k % 29 == 5 else ""
        prepared.force = at_once.force = force
        expected = at_once.decide(EngineInput(record.cycle, measured, record.applied), request_now, candidates)
        decision = prepared.decide(engine, request_now, candidates)
        for name in ("actuation", "predicted", "costs"):
            np.testing.assert_array_equal(getattr(decision, name), getattr(expected, name), err_msg=f"cycle {k}")
        for item in dataclasses.fields(Decision):
            if item.name not in ("actuation", "predicted", "costs"):
                assert getattr(decision, item.name) == getattr(expected, item.name), f"cycle {k}: {item.name}"
        sources.add((decision.chosen, "refined" in decision.reason, decision.operating_state))
        record = simulation.advance(decision.actuation)
    chosen = {chosen for chosen, _, _ in sources}
    assert {"ppo", "td3"} <= chosen and any(refined for _, refined, _ in sources)
    assert {state for _, _, state in sources} >= {STEADY, TRANSIENT}
