"""The fallback map: a safe steady-state actuation for each load request, what the selector applies when no
candidate passes.

The map is a table of K knots, load requests ``imep_ref_bar`` (strictly
increasing) and the actuation for each (K, 4), evaluated by piecewise-linear
interpolation between the knots and held constant beyond the first and last.
Every knot lies inside the actuator bounds of ``h2df_common.signals``, so every
value of the map does too (an interpolation of points inside a box stays in it).

The artifact is a directory in the layout of ``h2df_common.artifact``:
``weights.npz`` with ``imep_ref_bar`` (K,) and ``actuation`` (K, 4), and
``spec.json``::

    format, version      "h2df-fallback-map", 1
    knots                K
    actuators            the four actuators with name, unit, lower, upper (must equal h2df_common.signals)
    margin               the fit kept every steady-state output at most (1 - margin) x its hard limit
    plant                the GRU plant artifact the map was verified with: path, sha256
    fit                  how it was fitted: method in words, configuration, data
    verification         per knot (and between knots): the GRU's steady-state outputs, the IMEP error,
                         each output's margin to its hard limit; and a summary
    provenance           data hash, config, git revision, creation time

``h2df agent fit-fallback`` (``h2df_training.fallback_fit``) fits it;
:func:`load_fallback_map` checks all of it and raises
:class:`FallbackMapError` naming the file, what is wrong and what to do.
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Mapping

import numpy as np
from h2df_common.artifact import (SPEC_FILE, WEIGHTS_FILE, check_spec_header, check_weights, read_artifact,
                                 write_artifact)
from h2df_common.signals import ACTUATORS, clip_to_bounds

FORMAT = "h2df-fallback-map"
"""The ``format`` field of every fallback map spec."""
FORMAT_VERSION = 1
"""The spec version this module writes and reads."""

KNOTS_KEY = "imep_ref_bar"
"""``weights.npz`` key of the knots' load requests (K,), bar."""
ACTUATION_KEY = "actuation"
"""``weights.npz`` key of the knots' actuation (K, 4), message units in ``h2df_common.signals.ACTUATORS`` order."""

DEFAULT_FALLBACK_MAP_DIR = pathlib.Path(__file__).resolve().parent / "data" / "fallback_map"
"""The map shipped with h2df_agent: fitted to Test_502 and verified with the shipped GRU plant."""

REMEDY = "re-fit the map with `h2df agent fit-fallback` (it writes DIR/fallback_map/)"


class FallbackMapError(ValueError):
    """A fallback map artifact that cannot be used; the message says what is wrong and what to do."""


def actuator_signals() -> list[dict]:
    """The actuator entries of a spec: each actuator's name, unit and bounds, in signal order."""
    return [{"name": a.name, "unit": a.unit, "lower": a.lower, "upper": a.upper} for a in ACTUATORS]


def fallback_map_spec(knots: int, margin: float, plant: Mapping, fit: Mapping, verification: Mapping,
                      provenance: Mapping) -> dict:
    """A fallback map spec (see the module docstring) for a map of ``knots`` knots."""
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "knots": int(knots),
        "actuators": actuator_signals(),
        "margin": float(margin),
        "plant": dict(plant),
        "fit": dict(fit),
        "verification": dict(verification),
        "provenance": dict(provenance),
    }


def _check_spec(spec, where: str) -> int:
    """The knot count of a valid ``spec``; else :class:`FallbackMapError` saying what is wrong in ``where``."""
    def fail(problem: str):
        raise FallbackMapError(f"{where}: {problem}; {REMEDY}")

    check_spec_header(spec, FORMAT, FORMAT_VERSION, "an h2df fallback map", fail)
    knots = spec.get("knots")
    if not (isinstance(knots, int) and not isinstance(knots, bool) and knots >= 1):
        fail(f"'knots' is {knots!r}, expected a positive integer")
    if spec.get("actuators") != actuator_signals():
        fail(f"'actuators' is {spec.get('actuators')!r}, but the actuators of h2df_common.signals are "
             f"{actuator_signals()} (a map fitted for other bounds)")
    margin = spec.get("margin")
    if not (isinstance(margin, (int, float)) and not isinstance(margin, bool) and math.isfinite(margin)
            and 0.0 <= margin < 1.0):
        fail(f"'margin' is {margin!r}, expected a number in [0, 1)")
    plant = spec.get("plant")
    if not (isinstance(plant, dict) and isinstance(plant.get("path"), str) and isinstance(plant.get("sha256"), str)):
        fail(f"'plant' is {plant!r}, expected an object with the verifying plant artifact's 'path' and 'sha256'")
    for key in ("fit", "verification", "provenance"):
        if not isinstance(spec.get(key), dict):
            fail(f"'{key}' must be a JSON object")
    return knots


class FallbackMap:
    """Load request [bar] -> safe steady-state actuation (4,), piecewise linear, held beyond the end knots."""

    def __init__(self, weights: Mapping[str, np.ndarray], spec: dict, source: pathlib.Path | None = None):
        """A map from ``imep_ref_bar`` and ``actuation`` ``weights`` and a ``spec`` (see :func:`fallback_map_spec`).

        Raises :class:`FallbackMapError` when they do not fit together, the
        knots are not strictly increasing, or an actuation lies outside the
        actuator bounds; ``source``, the artifact directory, names the files.
        """
        knots = _check_spec(spec, str(source / SPEC_FILE) if source else "fallback map spec")
        where = str(source / WEIGHTS_FILE) if source else "fallback map weights"
        checked = check_weights(weights, {KNOTS_KEY: (knots,), ACTUATION_KEY: (knots, len(ACTUATORS))}, where,
                                f"the {knots} knots of the spec", FallbackMapError, REMEDY)
        requests, actuation = checked[KNOTS_KEY], checked[ACTUATION_KEY]
        if np.any(np.diff(requests) <= 0.0):
            raise FallbackMapError(f"{where}: the knots {requests.tolist()} are not strictly increasing; {REMEDY}")
        if np.any(clip_to_bounds(actuation) != actuation):
            raise FallbackMapError(f"{where}: an actuation lies outside the actuator bounds; {REMEDY}")
        self.spec = spec
        self.source = source
        self.knots = requests
        """(K,) the knots' load requests [bar], strictly increasing."""
        self.actuation_at_knots = actuation
        """(K, 4) the actuation at each knot, message units."""
        self.margin: float = float(spec["margin"])
        """The margin to the hard limits the map was verified with."""

    def actuation(self, imep_ref_bar) -> np.ndarray:
        """The actuation (4,) for a load request [bar], or (n, 4) for n requests; a new array inside the bounds.

        A non-finite request raises ``ValueError`` (there is no safe answer to
        a request that is not a number).
        """
        request = np.asarray(imep_ref_bar, dtype=float)
        if not np.all(np.isfinite(request)):
            raise ValueError(f"the fallback map needs a finite load request, got {imep_ref_bar}")
        knots, at_knots = self.knots, self.actuation_at_knots
        if len(knots) == 1:
            return np.broadcast_to(at_knots[0], (*request.shape, len(ACTUATORS))).copy()
        request = np.minimum(np.maximum(request, knots[0]), knots[-1])
        right = np.minimum(np.searchsorted(knots, request, side="right"), len(knots) - 1)
        left = right - 1
        weight = ((request - knots[left]) / (knots[right] - knots[left]))[..., None]
        return at_knots[left] + weight * (at_knots[right] - at_knots[left])


def save_fallback_map(path: str | pathlib.Path, weights: Mapping[str, np.ndarray], spec: dict) -> pathlib.Path:
    """Write the artifact directory ``path``; return it.

    Checks ``weights`` and ``spec`` as :func:`load_fallback_map` does first
    (:class:`FallbackMapError`), never overwrites (``FileExistsError`` if
    ``path`` exists), and appears complete or not at all.
    """
    FallbackMap(weights, spec)
    return write_artifact(path, weights, spec, "fallback map")


def load_fallback_map(path: str | pathlib.Path = DEFAULT_FALLBACK_MAP_DIR) -> FallbackMap:
    """The fallback map of the artifact directory ``path`` (default: the shipped one), checked."""
    weights, spec = read_artifact(path, "fallback map", REMEDY, FallbackMapError)
    return FallbackMap(weights, spec, source=pathlib.Path(path))
