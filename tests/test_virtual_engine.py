"""The virtual engine: trends everywhere, saturation, seeding, variability, thermal lag, knock, parameter files."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from h2df_common.signals import ACTUATOR_LOWER, ACTUATOR_UPPER, BASE_CALIBRATION, clip_to_bounds
from h2df_plant.virtual_engine import (
    VirtualEngine,
    VirtualEngineParams,
    default_params,
    open_loop,
    steady_state,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from h2df_training.dataset import split_chronological
from h2df_training.engine_data import as_cycles
from h2df_training.engine_fit import run_open_loop

PARAMS = default_params()
QUIET = dataclasses.replace(PARAMS, variability_scale=0.0)
SPAN = ACTUATOR_UPPER - ACTUATOR_LOWER
BEYOND = 0.05
"""How far past the actuator bounds (as a fraction of their span) the model's physics must keep its trends."""

DOI_MAIN, P2M, SOI, DOI_H2 = range(4)
IMEP, NOX, SOOT, MPRR = range(4)
TRENDS = [  # (what, actuator, +1 rises / -1 falls as the actuator increases)
    (IMEP, DOI_MAIN, +1), (IMEP, DOI_H2, +1),
    (NOX, DOI_MAIN, +1), (NOX, DOI_H2, +1), (NOX, SOI, +1),
    (MPRR, SOI, +1), (MPRR, DOI_H2, +1),
    (SOOT, DOI_MAIN, +1),
    ("share", DOI_H2, +1), ("share", DOI_MAIN, -1),
]
TREND_IDS = [f"{'imep nox soot mprr'.split()[w] if isinstance(w, int) else w}-{'doi_main p2m soi doi_h2'.split()[a]}"
             for w, a, _ in TRENDS]


def _value(state, what) -> np.ndarray:
    return state.h2_energy_share_pct if what == "share" else state.outputs[..., what]


@st.composite
def operating_point_and_step(draw, actuator: int, beyond: float):
    """An actuation inside the bounds widened by ``beyond`` spans, and a positive step of one actuator that stays
    inside them."""
    lower, upper = ACTUATOR_LOWER - beyond * SPAN, ACTUATOR_UPPER + beyond * SPAN
    step = draw(st.floats(0.01, 0.3)) * SPAN[actuator]
    point = np.array([draw(st.floats(lo, hi - (step if j == actuator else 0.0)))
                      for j, (lo, hi) in enumerate(zip(lower, upper))])
    return point, step


@pytest.mark.parametrize(("what", "actuator", "sign"), TRENDS, ids=TREND_IDS)
@pytest.mark.parametrize("beyond", [0.0, BEYOND], ids=["engine within bounds", "physics beyond bounds"])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_trends_hold_at_every_operating_point(what, actuator, sign, beyond, data):
    point, step = data.draw(operating_point_and_step(actuator, beyond))
    moved = point.copy()
    moved[actuator] += step
    saturate = beyond == 0.0
    before = _value(steady_state(QUIET, point, saturate=saturate), what)
    after = _value(steady_state(QUIET, moved, saturate=saturate), what)
    assert sign * (after - before) > 0.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1e4, 1e4), min_size=4, max_size=4))
def test_outputs_stay_physical_far_outside_the_data(actuation):
    for saturate in (True, False):
        state = steady_state(QUIET, np.array(actuation), saturate=saturate)
        assert np.all(np.isfinite(state.outputs)) and np.all(state.outputs >= 0.0)
        assert np.isfinite(state.ca50_deg) and 0.0 <= state.h2_energy_share_pct <= 100.0


def test_actuation_saturates_at_the_signal_bounds():
    engine = VirtualEngine(QUIET)
    wild = np.array([0.9, 100.0, -25.0, 6.0])
    state = engine.step(wild)
    assert state.saturated
    np.testing.assert_array_equal(state.applied, clip_to_bounds(wild))
    inside = engine.step(BASE_CALIBRATION)
    assert not inside.saturated


@pytest.mark.parametrize(("actuation", "match"), [
    ([0.3, np.nan, 0.0, 3.0], "finite"),
    ([0.3, 1000.0, np.inf, 3.0], "finite"),
    ([0.3, 1000.0, 0.0], "shape"),
])
def test_bad_actuation_is_refused(actuation, match):
    with pytest.raises(ValueError, match=match):
        VirtualEngine(PARAMS).step(np.array(actuation))


def _run(engine: VirtualEngine, cycles: int = 50) -> np.ndarray:
    base = BASE_CALIBRATION
    return np.array([engine.step(base + 0.1 * np.sin(k) * SPAN * 0.2).outputs for k in range(cycles)])


def test_same_seed_same_outputs_and_reset_replays():
    first, second = VirtualEngine(PARAMS, seed=7), VirtualEngine(PARAMS, seed=7)
    outputs = _run(first)
    np.testing.assert_array_equal(outputs, _run(second))
    assert not np.array_equal(outputs, _run(VirtualEngine(PARAMS, seed=8)))
    first.reset(seed=7)
    np.testing.assert_array_equal(outputs, _run(first))


def test_stepping_equals_the_vectorised_open_loop():
    actuation = BASE_CALIBRATION + np.outer(np.sin(np.arange(300) / 7.0), 0.2 * SPAN)
    engine = VirtualEngine(QUIET)
    engine.reset(actuation=actuation[0])
    stepped = np.array([engine.step(u).outputs for u in actuation])
    np.testing.assert_allclose(stepped, open_loop(QUIET, actuation)[0], rtol=1e-12)


def test_a_batch_steps_like_separate_engines():
    actuation = np.array([BASE_CALIBRATION, ACTUATOR_LOWER, ACTUATOR_UPPER])
    batch = VirtualEngine(QUIET, batch_size=3)
    singles = [VirtualEngine(QUIET) for _ in range(3)]
    for _ in range(20):
        together = batch.step_batch(actuation)
        apart = [engine.step(u) for engine, u in zip(singles, actuation)]
    np.testing.assert_allclose(together.outputs, [s.outputs for s in apart], rtol=1e-12)
    with pytest.raises(ValueError, match="step_batch"):
        batch.step(actuation[0])



def test_a_single_engine_steps_as_a_batch_of_one_as_it_does_alone():
    alone, as_batch = VirtualEngine(PARAMS, seed=3), VirtualEngine(PARAMS, seed=3)
    for k in range(30):
        u = BASE_CALIBRATION + 0.3 * np.sin(k) * SPAN
        state, batch = alone.step(u), as_batch.step_batch(u[None, :])
        assert batch.outputs.shape == (1, 4) and batch.saturated.shape == batch.ca50_deg.shape == (1,)
        np.testing.assert_array_equal(batch.outputs[0], state.outputs)
        np.testing.assert_array_equal(batch.applied[0], state.applied)
        assert (bool(batch.saturated[0]), float(batch.ca50_deg[0])) == (state.saturated, state.ca50_deg)

def _lag_one_autocorrelation(x: np.ndarray) -> np.ndarray:
    x = x - x.mean(axis=0)
    return np.sum(x[1:] * x[:-1], axis=0) / np.sum(x ** 2, axis=0)


def test_variability_matches_the_data_residual_spread(test_502):
    cycles = as_cycles(test_502)
    train, val, _ = split_chronological(cycles)
    start = len(train) + len(val)
    run = run_open_loop(PARAMS, cycles.actuation, start, len(cycles), seed=3)
    simulated = np.log(run.with_variability / run.deterministic)
    measured = np.log(np.maximum(cycles.outputs[start:], 0.01 * np.median(cycles.outputs, axis=0))
                      / run.deterministic)
    ratio = simulated.std(axis=0) / measured.std(axis=0)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), f"variability / data spread per output: {ratio}"
    autocorrelation_gap = _lag_one_autocorrelation(simulated) - _lag_one_autocorrelation(measured)
    assert np.all(np.abs(autocorrelation_gap) < 0.3), f"autocorrelation, simulated - data: {autocorrelation_gap}"


def test_thermal_state_follows_a_load_step_with_its_time_constant():
    tau = PARAMS.thermal_time_constant_cycles
    assert 10.0 <= tau <= 100.0, "the thermal state is meant to be slow: tens of cycles"
    base = BASE_CALIBRATION
    loaded = base + np.array([0.02, 0.0, 0.0, 0.0])
    engine = VirtualEngine(QUIET)
    ca50 = np.array([engine.step(loaded).ca50_deg for _ in range(int(10 * tau))])
    settled = steady_state(QUIET, loaded).ca50_deg
    remaining = (ca50 - settled) / (ca50[0] - settled)
    # a first-order lag keeps exp(-k / tau) of the step after k cycles
    assert remaining[int(round(tau))] == pytest.approx(np.exp(-1.0), abs=0.05)
    assert abs(ca50[-1] - settled) < 1e-3


def test_no_abnormal_combustion_at_the_base_calibration():
    engine = VirtualEngine(PARAMS, seed=1)
    assert not any(engine.step(BASE_CALIBRATION).abnormal_combustion for _ in range(300))


KNOCKING = np.array([0.5, 1400.0, 10.0, 4.0])
"""High hydrogen, high load, early phasing."""


def test_abnormal_combustion_escalates_mprr_at_high_share_load_and_early_phasing():
    engine = VirtualEngine(QUIET)
    states = [engine.step(KNOCKING) for _ in range(int(5 * PARAMS.thermal_time_constant_cycles))]
    assert all(s.abnormal_combustion for s in states[-10:])
    mprr = np.array([s.outputs[MPRR] for s in states])
    assert mprr[-1] > mprr[0], "MPRR should keep climbing as the thermal load builds up"
    no_knock = steady_state(dataclasses.replace(QUIET, knock_gain=0.0), KNOCKING).outputs[MPRR]
    assert mprr[-1] > 1.5 * no_knock


@pytest.mark.parametrize(("actuator", "milder"), [(DOI_H2, 2.5), (SOI, -2.0)],
                         ids=["less hydrogen (share and load)", "later phasing"])
def test_knocking_stops_with_less_hydrogen_or_later_phasing(actuator, milder):
    calmer = KNOCKING.copy()
    calmer[actuator] = milder
    assert steady_state(QUIET, KNOCKING).abnormal_combustion
    assert not steady_state(QUIET, calmer).abnormal_combustion


def test_params_round_trip_through_json(tmp_path):
    path = tmp_path / "engine.json"
    PARAMS.save(path, provenance={"note": "test"})
    assert VirtualEngineParams.load(path) == PARAMS
    assert json.loads(path.read_text())["provenance"] == {"note": "test"}


def _document(**params_changes) -> dict:
    values = {**PARAMS.to_dict(), **params_changes}
    return {"format": "h2df-virtual-engine-params/1", "params": values}


@pytest.mark.parametrize(("content", "match"), [
    ("{not json", "not a JSON file"),
    (json.dumps({"format": "something else", "params": {}}), "format"),
    (json.dumps(_document(unheard_of=1.0)), r"unknown parameters \['unheard_of'\]"),
    (json.dumps({"format": "h2df-virtual-engine-params/1",
                 "params": {k: v for k, v in PARAMS.to_dict().items() if k != "nox_ref_ppm"}}),
     r"missing parameters \['nox_ref_ppm'\]"),
    (json.dumps(_document(nox_ref_ppm="lots")), "nox_ref_ppm .* not a finite number"),
    (json.dumps(_document(variability_rel=[0.1, 0.2])), "variability_rel needs 4 values"),
    (json.dumps(_document(nox_delay_cycles=2.5)), "whole number"),
])
def test_bad_params_files_say_what_is_wrong(tmp_path, content, match):
    path = tmp_path / "engine.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=match):
        VirtualEngineParams.load(path)


def test_missing_params_file_is_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        VirtualEngineParams.load(tmp_path / "absent.json")
