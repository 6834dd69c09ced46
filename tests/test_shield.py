"""The shield's bounds-and-rate-limit stage: action mapping (and back), clipping, rate limits, rejection, flags."""

from __future__ import annotations

import numpy as np
import pytest
from h2df_agent.shield import (CLIPPED_BOUNDS, INCREMENT_DEAD_ZONE, NON_FINITE, RATE_LIMITED, action_to_actuation,
                               actuation_to_action, bound_and_rate_limit, increment_to_actuation)
from h2df_common import signals
from h2df_common.msgtypes import message_class
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

LOWER, UPPER, STEP = signals.ACTUATOR_LOWER, signals.ACTUATOR_UPPER, signals.ACTUATOR_MAX_STEP
BASE = signals.BASE_CALIBRATION


def test_flags_are_the_actuation_message_bits():
    actuation = message_class("h2df_msgs/msg/Actuation")
    assert (CLIPPED_BOUNDS, RATE_LIMITED, NON_FINITE) == (
        actuation.SHIELD_CLIPPED_BOUNDS, actuation.SHIELD_RATE_LIMITED, actuation.SHIELD_NON_FINITE)


@pytest.mark.parametrize(("action", "expected"), [(-1.0, LOWER), (1.0, UPPER), (0.0, (LOWER + UPPER) / 2)])
def test_actions_map_onto_the_actuator_bounds(action, expected):
    np.testing.assert_allclose(action_to_actuation(np.full(4, action)), expected, rtol=1e-15)
    assert action_to_actuation(np.full((3, 4), action, dtype=np.float32)).shape == (3, 4)


@settings(max_examples=200, deadline=None)
@given(action=arrays(float, (2, 4), elements=st.floats(-1.5, 1.5)))
def test_actuation_to_action_inverts_action_to_actuation(action):
    actuation = action_to_actuation(action)
    np.testing.assert_allclose(actuation_to_action(actuation), action, rtol=0, atol=1e-12)
    np.testing.assert_allclose(action_to_actuation(actuation_to_action(actuation)), actuation, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(actuation_to_action(np.array([LOWER, UPPER])), [[-1.0] * 4, [1.0] * 4])


def test_an_increment_inside_the_dead_zone_holds_and_a_full_one_is_still_a_full_step():
    zoned = INCREMENT_DEAD_ZONE > 0
    assert zoned.any() and (INCREMENT_DEAD_ZONE < 0.5).all()
    inside = np.where(zoned, 0.999 * INCREMENT_DEAD_ZONE, 0.0)
    np.testing.assert_array_equal(increment_to_actuation(inside, BASE), BASE)   # the answer to scatter: no move
    np.testing.assert_array_equal(increment_to_actuation(-inside, BASE), BASE)
    for full in (1.0, -1.0):
        np.testing.assert_allclose(increment_to_actuation(np.full(4, full), BASE), BASE + full * STEP, rtol=1e-15)
    half = increment_to_actuation(np.full(4, 0.5), BASE) - BASE
    np.testing.assert_allclose(half, (0.5 - INCREMENT_DEAD_ZONE) / (1.0 - INCREMENT_DEAD_ZONE) * STEP, rtol=1e-12)
    np.testing.assert_allclose(half[~zoned], 0.5 * STEP[~zoned], rtol=1e-12)   # without a dead zone: linear
    beyond = increment_to_actuation(np.full((3, 4), 0.5), np.tile(BASE, (3, 1))) - BASE
    assert beyond.shape == (3, 4) and (beyond > 0).all()


def test_a_small_change_inside_the_bounds_passes_unchanged():
    candidate = BASE + 0.5 * STEP
    result = bound_and_rate_limit(candidate, BASE)
    np.testing.assert_allclose(result.actuation, candidate, rtol=0, atol=1e-12)
    assert result.flags == 0 and result.flags.shape == ()


def test_a_large_change_is_limited_to_one_step_per_cycle():
    result = bound_and_rate_limit(UPPER, BASE)
    np.testing.assert_allclose(result.actuation, BASE + STEP, rtol=0, atol=1e-12)
    assert result.flags == RATE_LIMITED


def test_a_candidate_outside_the_bounds_is_clipped_then_rate_limited():
    last = UPPER - 0.5 * STEP
    result = bound_and_rate_limit(UPPER + 10.0 * STEP, last)
    np.testing.assert_allclose(result.actuation, UPPER, rtol=0, atol=1e-12)
    assert result.flags == CLIPPED_BOUNDS
    far = bound_and_rate_limit(LOWER - 1.0, UPPER)
    np.testing.assert_allclose(far.actuation, UPPER - STEP, rtol=0, atol=1e-12)
    assert far.flags == CLIPPED_BOUNDS | RATE_LIMITED


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_candidate_is_rejected_and_the_last_actuation_held(bad):
    candidates = np.array([BASE, BASE + 0.5 * STEP])
    candidates[0, 2] = bad
    last = np.array([BASE, BASE])
    result = bound_and_rate_limit(candidates, last)
    np.testing.assert_array_equal(result.actuation[0], BASE)
    np.testing.assert_allclose(result.actuation[1], candidates[1], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(result.flags, [NON_FINITE, 0])
    np.testing.assert_array_equal(result.rejected, [True, False])


def test_batched_rows_are_shielded_independently():
    rng = np.random.default_rng(3)
    last = rng.uniform(LOWER, UPPER, size=(5, 4))
    candidates = action_to_actuation(rng.uniform(-1.3, 1.3, size=(5, 4)))
    batch = bound_and_rate_limit(candidates, last)
    for i in range(5):
        single = bound_and_rate_limit(candidates[i], last[i])
        np.testing.assert_array_equal(batch.actuation[i], single.actuation)
        assert batch.flags[i] == single.flags


@settings(max_examples=200, deadline=None)
@given(action=arrays(float, 4, elements=st.floats(-1e6, 1e6) | st.sampled_from([np.nan, np.inf, -np.inf])),
       last_fraction=arrays(float, 4, elements=st.floats(0.0, 1.0)))
def test_whatever_the_policy_asks_the_result_is_safe_to_apply(action, last_fraction):
    last = LOWER + last_fraction * (UPPER - LOWER)
    result = bound_and_rate_limit(action_to_actuation(action), last)
    u = result.actuation
    assert np.all(np.isfinite(u))
    assert np.all(u >= LOWER) and np.all(u <= UPPER)
    assert np.all(np.abs(u - last) <= STEP * (1 + 1e-9))
    assert bool(result.rejected) == (not np.all(np.isfinite(action)))
