"""The bounds-and-rate-limit stage of the safety shield, shared by the Gymnasium env and the selector node.

A policy acts in ``[-1, 1]^4``; :func:`action_to_actuation` maps that
linearly onto the actuator bounds of ``h2df_plant.signals``
(``lower + (action + 1) / 2 * (upper - lower)``), and :func:`actuation_to_action`
back (for a controller that gives actuation, such as the NMPC, in a loop that
takes actions). :func:`bound_and_rate_limit`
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
from h2df_plant.bag import message_class
from h2df_plant.signals import ACTUATOR_LOWER, ACTUATOR_MAX_STEP, ACTUATOR_UPPER, clip_to_bounds, limit_rate

Actuation = message_class("h2df_msgs/msg/Actuation")
"""The rosbags Actuation class, for its SHIELD_* constants (defined once, in the .msg file)."""

CLIPPED_BOUNDS = np.uint32(Actuation.SHIELD_CLIPPED_BOUNDS)
RATE_LIMITED = np.uint32(Actuation.SHIELD_RATE_LIMITED)
NON_FINITE = np.uint32(Actuation.SHIELD_NON_FINITE)

_HALF_RANGE = (ACTUATOR_UPPER - ACTUATOR_LOWER) / 2.0


def action_to_actuation(action: np.ndarray) -> np.ndarray:
    """A policy's action (..., 4) in [-1, 1] as actuation in message units: -1 the lower bound, +1 the upper.

    ``lower + (action + 1) / 2 * (upper - lower)``; values outside [-1, 1] map
    outside the bounds (the shield clips them). A new float64 array.
    """
    return ACTUATOR_LOWER + (np.asarray(action, dtype=float) + 1.0) * _HALF_RANGE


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


def bound_and_rate_limit(candidate: np.ndarray, last_applied: np.ndarray) -> ShieldResult:
    """The candidate actuation (..., 4) made safe to apply after ``last_applied`` (..., 4), message units.

    ``last_applied`` must itself be within the bounds (an earlier result of
    this function, or the plant's starting actuation).
    """
    candidate = np.asarray(candidate, dtype=float)
    all_finite = np.isfinite(candidate).all()
    if all_finite:
        wanted = candidate
    else:
        finite = np.isfinite(candidate).all(axis=-1)
        wanted = np.where(finite[..., None], candidate, last_applied)
    bounded = clip_to_bounds(wanted)
    clipped = (bounded != wanted).any(axis=-1)
    too_fast = (np.abs(bounded - last_applied) > ACTUATOR_MAX_STEP).any(axis=-1)
    flags = clipped * CLIPPED_BOUNDS
    flags |= too_fast * RATE_LIMITED
    if not all_finite:
        flags |= ~finite * NON_FINITE
    return ShieldResult(actuation=limit_rate(bounded, last_applied), flags=flags)
