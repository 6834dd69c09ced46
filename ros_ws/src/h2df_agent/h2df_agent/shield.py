"""The bounds-and-rate-limit stage of the safety shield, shared by the Gymnasium env and the selector node.

A policy acts in ``[-1, 1]^4``, in one of two action modes (:data:`ACTION_MODES`):

- ``absolute`` (the paper's): :func:`action_to_actuation` maps the action
  linearly onto the actuator bounds of ``h2df_common.signals``
  (``lower + (action + 1) / 2 * (upper - lower)``), and :func:`actuation_to_action`
  back (for a controller that gives actuation, such as the NMPC, in a loop
  that takes actions);
- ``increment``: :func:`increment_to_actuation` adds the action times the
  per-cycle step to the last applied actuation (``last + action * max_step``):
  +1 is the largest step the rate limit allows, 0 holds. A policy acting so
  can neither ask for more than the actuator does in one cycle nor swing
  across its range, and holding still is its simplest action. An actuator
  with a dead zone (:data:`INCREMENT_DEAD_ZONE`) holds for an action inside
  it and moves by the excess beyond it, rescaled so that +1 is still a full
  step.

:func:`to_actuation` maps either. :func:`bound_and_rate_limit`
then makes a candidate actuation safe to apply after the last applied one:

1. a candidate with any non-finite value is rejected: the last applied
   actuation is held (``SHIELD_NON_FINITE``);
2. it is clipped into the bounds (``signals.clip_to_bounds``,
   ``SHIELD_CLIPPED_BOUNDS`` where that changed anything);
3. each change from the last applied actuation is limited to the per-cycle
   step (``signals.limit_rate``, ``SHIELD_RATE_LIMITED`` where that changed
   anything).

The flags are the ``SHIELD_*`` bits of ``h2df_msgs/Actuation``, read from the
message definition. The selector adds its predicted-constraint check on top
of this stage. Batched: arrays (n, 4) give flags (n,); one actuation (4,)
gives a flags array of shape ().
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from h2df_common.msgtypes import message_class
from h2df_common.signals import ACTUATOR_LOWER, ACTUATOR_MAX_STEP, ACTUATOR_UPPER, clip_to_bounds, limit_rate

Actuation = message_class("h2df_msgs/msg/Actuation")
"""The rosbags Actuation class, for its SHIELD_* constants (defined once, in the .msg file)."""

CLIPPED_BOUNDS = np.uint32(Actuation.SHIELD_CLIPPED_BOUNDS)
RATE_LIMITED = np.uint32(Actuation.SHIELD_RATE_LIMITED)
NON_FINITE = np.uint32(Actuation.SHIELD_NON_FINITE)

_HALF_RANGE = (ACTUATOR_UPPER - ACTUATOR_LOWER) / 2.0

_FLAGGED_STEP = ACTUATOR_MAX_STEP * (1.0 + 1e-9)
"""A change is flagged as rate-limited above this: a full-step increment, last + 1.0 * max_step, differs from
max_step in the last bits and is no intervention."""

ABSOLUTE, INCREMENT = "absolute", "increment"
ACTION_MODES = (ABSOLUTE, INCREMENT)
"""How a policy's action in [-1, 1]^4 becomes an actuation (see the module docstring)."""
DEFAULT_ACTION_MODE = INCREMENT
"""The action mode of the shipped policies."""


def action_to_actuation(action: np.ndarray) -> np.ndarray:
    """A policy's action (..., 4) in [-1, 1] as actuation in message units: -1 the lower bound, +1 the upper.

    ``lower + (action + 1) / 2 * (upper - lower)``; values outside [-1, 1] map
    outside the bounds (the shield clips them). A new float64 array.
    """
    return ACTUATOR_LOWER + (np.asarray(action, dtype=float) + 1.0) * _HALF_RANGE


INCREMENT_DEAD_ZONE = np.array([0.0, 0.0, 0.0, 0.05])
"""Per actuator (signal order), the share of its rate limit that an increment action must exceed to move it: the
hydrogen injector ignores the policy's answers to the engine's cycle-to-cycle scatter (docs/control.md, "The
hydrogen injector's dead zone")."""

_DEAD_ZONE_SLOPE = 1.0 / (1.0 - INCREMENT_DEAD_ZONE)


def increment_to_actuation(action: np.ndarray, last_applied: np.ndarray) -> np.ndarray:
    """A policy's action (..., 4) in [-1, 1] as a step from ``last_applied`` (..., 4): ``last + step * max_step``.

    ``step`` is the action through each actuator's dead zone ``d``
    (:data:`INCREMENT_DEAD_ZONE`): 0 where ``|action| <= d``, else
    ``sign(action) * (|action| - d) / (1 - d)``, so that 0 holds and +-1 is a
    full step. Values outside [-1, 1] step further than the rate limit (the
    shield limits them). A new float64 array, message units.
    """
    action = np.asarray(action, dtype=float)
    step = np.sign(action) * np.maximum(np.abs(action) - INCREMENT_DEAD_ZONE, 0.0) * _DEAD_ZONE_SLOPE
    return np.asarray(last_applied, dtype=float) + step * ACTUATOR_MAX_STEP


def to_actuation(mode: str, action: np.ndarray, last_applied: np.ndarray) -> np.ndarray:
    """The actuation (..., 4) that ``action`` in action mode ``mode`` asks for after ``last_applied``."""
    if mode == ABSOLUTE:
        return action_to_actuation(action)
    if mode == INCREMENT:
        return increment_to_actuation(action, last_applied)
    raise ValueError(f"action mode {mode!r} is not one of {', '.join(ACTION_MODES)}")


def actuation_to_action(actuation: np.ndarray) -> np.ndarray:
    """Actuation (..., 4) in message units as the action that :func:`action_to_actuation` maps onto it.

    The inverse of :func:`action_to_actuation`: the bounds map to -1 and +1. A new float64 array.
    """
    return (np.asarray(actuation, dtype=float) - ACTUATOR_LOWER) / _HALF_RANGE - 1.0


@dataclass(frozen=True)
class ShieldResult:
    """What the shield lets through: an actuation that is safe to apply, and what it changed."""

    actuation: np.ndarray
    """(..., 4) the actuation to apply, message units: within the bounds and rate limits, always finite."""
    flags: np.ndarray
    """(...) uint32 ``Actuation.SHIELD_*`` bits per actuation."""

    @property
    def rejected(self) -> np.ndarray:
        """(...) bool: candidates refused (non-finite), for which the last applied actuation is held."""
        return (self.flags & NON_FINITE) != 0


def bound_and_rate_limit(candidate: np.ndarray, last_applied: np.ndarray,
                         bounds: tuple[np.ndarray, np.ndarray] = (ACTUATOR_LOWER, ACTUATOR_UPPER)) -> ShieldResult:
    """The candidate actuation (..., 4) made safe to apply after ``last_applied`` (..., 4), message units.

    ``bounds`` (lower, upper), each (4,): the actuators' own, or narrower (the selector's range of its model's
    data). A ``last_applied`` outside them is left at the rate limit.
    """
    candidate = np.asarray(candidate, dtype=float)
    all_finite = np.isfinite(candidate).all()
    if all_finite:
        wanted = candidate
    else:
        finite = np.isfinite(candidate).all(axis=-1)
        wanted = np.where(finite[..., None], candidate, last_applied)
    bounded = clip_to_bounds(wanted, *bounds)
    clipped = (bounded != wanted).any(axis=-1)
    too_fast = (np.abs(bounded - last_applied) > _FLAGGED_STEP).any(axis=-1)
    flags = clipped * CLIPPED_BOUNDS
    flags |= too_fast * RATE_LIMITED
    if not all_finite:
        flags |= ~finite * NON_FINITE
    return ShieldResult(actuation=limit_rate(bounded, last_applied), flags=flags)
