"""The reward: each term against hand-computed values, the staging bonus's shape, the weights' checks."""

from __future__ import annotations

import numpy as np
import pytest
from h2df_agent.objective import Objective, ObjectiveConfig, RewardTerms, staging_bonus
from h2df_common.signals import ACTUATOR_LOWER, ACTUATOR_MAX_STEP, ACTUATOR_UPPER, actuator, output

CONFIG = ObjectiveConfig(alpha=2.0, q_tracking=3.0, q_tracking_abs=13.0, q_mprr=5.0, q_emissions=7.0, beta=0.5,
                         r_actuators=(1.0, 2.0, 3.0, 4.0), c_change=(0.1, 0.2, 0.3, 0.4), zeta=11.0)
"""Weights all different, so that a term taking another's weight shows."""

REFERENCE = np.array([7.0])
OUTPUTS = np.array([[6.5, 700.0, 0.4, 9.0]])
ACTUATION = np.array([[0.3, 900.0, 0.0, 3.0]])


def scaled(signal, value):
    return (value - signal.scale_mean) / signal.scale_std


def test_each_term_equals_its_hand_computed_value():
    previous = ACTUATION - [[0.002, 1.0, -0.1, 0.12]]
    terms = Objective(CONFIG)(REFERENCE, OUTPUTS, ACTUATION, previous)
    imep, nox, soot, mprr = (output(name) for name in ("imep", "nox", "soot", "mprr"))
    expected = {
        "tracking": -2.0 * (3.0 * (0.5 / imep.scale_std) ** 2 + 13.0 * 0.5 / imep.scale_std),
        "mprr": -2.0 * 5.0 * scaled(mprr, 9.0) ** 2,
        "emissions": -2.0 * 7.0 * (scaled(nox, 700.0) ** 2 + scaled(soot, 0.4) ** 2),
        "effort": -0.5 * sum(r * scaled(actuator(name), u) ** 2 for r, name, u in zip(
            (1.0, 2.0, 3.0, 4.0), ("doi_main", "p2m", "soi_main", "doi_h2"), ACTUATION[0])),
        "staging": 0.0025,          # a 0.5 bar error: 5 - log10(5e4 Pa) = 0.3, floor 0, 10^0
        "violation": 0.0,           # every output below its hard limit
        "change": -sum(c * (d / step) ** 2 for c, d, step in zip((0.1, 0.2, 0.3, 0.4), (0.002, 1.0, -0.1, 0.12),
                                                                 ACTUATOR_MAX_STEP)),
    }
    expected["total"] = sum(expected.values())
    assert terms.as_dict(0) == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_outputs_above_their_hard_limits_cost_zeta_times_the_scaled_excess():
    outputs = np.array([[10.5, 1900.0, 1.0, 16.0]])    # IMEP 0.5 bar, NOx 100 ppm, MPRR 1 bar/deg over; soot under
    terms = Objective(CONFIG)(np.array([10.0]), outputs, ACTUATION)
    excess = 0.5 / output("imep").scale_std + 100.0 / output("nox").scale_std + 1.0 / output("mprr").scale_std
    assert terms["violation"][0] == pytest.approx(-11.0 * excess, rel=1e-12)


@pytest.mark.parametrize(("error_bar", "bonus"), [
    (3.0, 0.00025),     # 1..10 bar: 10^-1
    (0.5, 0.0025),      # 0.1..1 bar: the paper's constant
    (-0.5, 0.0025),     # the sign of the error does not matter
    (0.05, 0.025),      # 0.01..0.1 bar: tenfold
    (0.02, 0.025),
    (0.005, 0.25),      # below the floor of 0.01 bar: as at the floor
    (0.0, 0.25),        # an exact hit stays finite
])
def test_staging_bonus_grows_tenfold_per_decade_of_smaller_error(error_bar, bonus):
    assert staging_bonus(np.array([error_bar]), 0.0025, 0.01)[0] == pytest.approx(bonus, rel=1e-12)


def test_staging_bonus_is_monotone_in_the_error_and_bounded_by_its_cap():
    config = ObjectiveConfig()
    errors = np.concatenate([[0.0], np.logspace(-6, 2, 2001)])
    bonus = staging_bonus(errors, config.staging_gain, config.staging_error_floor_bar)
    assert np.all(np.diff(bonus) <= 0.0)
    assert np.all(bonus > 0.0) and bonus.max() == pytest.approx(config.staging_cap)
    assert config.staging_cap == pytest.approx(0.25)


def test_the_error_floor_sets_the_cap():
    assert ObjectiveConfig(staging_error_floor_bar=0.001).staging_cap == pytest.approx(2.5)


def test_batched_engines_get_the_terms_each_would_get_alone():
    rng = np.random.default_rng(0)
    reference = rng.uniform(4.5, 8.8, 6)
    outputs = np.column_stack([rng.uniform(3, 11, 6), rng.uniform(100, 2000, 6), rng.uniform(0, 2, 6),
                               rng.uniform(1, 20, 6)])
    actuation = rng.uniform([0.17, 430, -10, 1.5], [0.5, 1400, 10, 4], (6, 4))
    objective = Objective()
    batch = objective(reference, outputs, actuation)
    assert batch.values.shape == (len(RewardTerms.NAMES), 6)
    for i in range(6):
        single = objective(reference[i:i + 1], outputs[i:i + 1], actuation[i:i + 1])
        np.testing.assert_allclose(batch.values[:, i], single.values[:, 0], rtol=1e-12)
    np.testing.assert_allclose(batch.total, batch.values[:-1].sum(axis=0), rtol=1e-12)


def test_the_selectors_cost_is_the_negative_reward_without_the_staging_bonus():
    rng = np.random.default_rng(1)
    outputs = np.column_stack([rng.uniform(3, 11, 6), rng.uniform(100, 2000, 6), rng.uniform(0, 2, 6),
                               rng.uniform(1, 20, 6)])   # some above their hard limits
    actuation = rng.uniform([0.17, 430, -10, 1.5], [0.5, 1400, 10, 4], (6, 4))
    previous = actuation[:1] + ACTUATOR_MAX_STEP * 0.5
    objective = Objective(CONFIG)
    terms = objective(np.full(6, 7.0), outputs, actuation, np.repeat(previous, 6, axis=0))
    np.testing.assert_allclose(objective.cost(7.0, outputs, actuation, previous),
                               terms["staging"] - terms.total, rtol=1e-12)
    scale = np.array([1.0, 0.5, 2.0, 0.0])   # each actuator's change weight scaled: the change term follows it
    scaled_change = objective.change_term(actuation, previous, scale)
    np.testing.assert_allclose(objective.cost(7.0, outputs, actuation, previous, scale),
                               terms["staging"] - terms.total + terms["change"] - scaled_change, rtol=1e-12)


def test_holding_the_actuation_pays_no_change_and_a_swing_between_the_rate_limits_pays_the_most():
    objective = Objective()
    middle = np.array([(ACTUATOR_LOWER + ACTUATOR_UPPER) / 2.0])
    assert objective(REFERENCE, OUTPUTS, middle, middle)["change"][0] == 0.0
    assert objective(REFERENCE, OUTPUTS, middle)["change"][0] == 0.0          # no previous cycle: nothing charged
    rng = np.random.default_rng(3)
    within = middle + rng.uniform(-1.0, 1.0, (500, 4)) * ACTUATOR_MAX_STEP   # every step within the rate limits
    changes = objective(np.full(500, 7.0), np.repeat(OUTPUTS, 500, axis=0), within, np.repeat(middle, 500, axis=0))
    swing = objective(REFERENCE, OUTPUTS, middle + ACTUATOR_MAX_STEP, middle)["change"][0]
    assert swing == pytest.approx(-sum(ObjectiveConfig().c_change), rel=1e-12)
    assert np.all(changes["change"] < 0.0) and np.all(changes["change"] >= swing)


def test_default_weights_put_tracking_first():
    """At a typical operating point a 1 bar tracking error costs more than all other costs together."""
    terms = Objective()(np.array([7.5]), np.array([[6.5, 600.0, 0.3, 8.0]]), np.array([[0.37, 1050.0, -2.0, 3.2]]))
    costs = terms.as_dict(0)
    assert -costs["tracking"] == pytest.approx(0.652 + 0.161, abs=1e-3)
    assert -costs["tracking"] > -(costs["mprr"] + costs["emissions"] + costs["effort"])


@pytest.mark.parametrize(("changes", "message"), [
    ({"zeta": -1.0}, "zeta = -1.0 must be finite and not negative"),
    ({"q_tracking": float("nan")}, "q_tracking"),
    ({"r_actuators": (1.0, 1.0, 1.0)}, "r_actuators needs 4 weights"),
    ({"c_change": (1.0, 1.0)}, "c_change needs 4 weights"),
    ({"q_tracking_abs": -0.1}, "q_tracking_abs = -0.1 must be finite"),
    ({"staging_error_floor_bar": 0.0}, "staging_error_floor_bar must be above 0 bar"),
])
def test_bad_weights_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        ObjectiveConfig(**changes)
