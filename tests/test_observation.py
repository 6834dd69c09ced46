"""The observation builder and the GRU observer: layout, scaling, memory of the last cycle, resynchronisation."""

from __future__ import annotations

import numpy as np
import pytest
from h2df_agent.observation import (DEFAULT_LAYOUT, DIFFERENCE_GAIN, ERROR_MEAN_CYCLES, GruObserver,
                                    ObservationBuilder, layout_of, observation_names, observation_scaling)
from h2df_common.artifact import provenance
from h2df_plant.gru import DEFAULT_ARCHITECTURE, GruPlant, plant_spec, weight_shapes
from h2df_common.signals import BASE_CALIBRATION, output

PAPER_LAYOUT = ("imep", "nox", "mprr", "imep_change", "nox_change", "imep_ref", "imep_ref_prev", "imep_error_prev")


@pytest.fixture(scope="module")
def plant() -> GruPlant:
    """A GRU plant of the published architecture with random weights, scaled like the data."""
    rng = np.random.default_rng(7)
    weights = {key: rng.normal(scale=0.3, size=shape) for key, shape in weight_shapes(DEFAULT_ARCHITECTURE).items()}
    spec = plant_spec([0.17, 422.0, -10.0, 1.5, -0.7], [0.33, 998.0, 25.0, 3.0, 12.4],
                      [-0.7, 11.1, 0.0, 0.7], [12.4, 1489.0, 10.0, 137.0], provenance({}, {}, 7))
    return GruPlant(weights, spec)


@pytest.mark.parametrize(("augment", "size"), [(True, 16), (False, 8)])
def test_the_paper_layout_is_the_papers(augment, size):
    names = observation_names(augment, layout="paper")
    assert len(names) == size and names[:8] == PAPER_LAYOUT
    assert names[8:] == tuple(f"gru_hidden_{i}" for i in range(size - 8))
    builder = ObservationBuilder(augment=augment, layout="paper")
    assert builder.names == names and builder.size == size
    assert layout_of(names) == ("paper", augment, size - 8)


@pytest.mark.parametrize(("augment", "size"), [(True, 21), (False, 13)])
def test_the_rate_aware_layout_adds_the_applied_actuation_and_the_mean_error_and_is_the_default(augment, size):
    names = observation_names(augment)
    assert DEFAULT_LAYOUT == "rate_aware" and len(names) == size and names[:8] == PAPER_LAYOUT
    assert names[8:13] == ("doi_main_applied", "p2m_applied", "soi_main_applied", "doi_h2_applied", "imep_error_mean")
    assert layout_of(names) == ("rate_aware", augment, size - 13)


def test_the_mean_error_is_an_exponential_mean_of_the_tracking_error_from_zero_at_reset():
    builder = ObservationBuilder(augment=False)
    applied = np.array([[0.3, 1000.0, 0.0, 3.0]])
    scale = observation_scaling(augment=False)[1][12]

    def observe(imep: float, request_next: float) -> float:
        return builder.observe(np.array([[imep, 500.0, 0.3, 5.0]]), np.array([request_next]), applied=applied)[0, 12]

    builder.reset(np.array([[6.0, 500.0, 0.3, 5.0]]), np.array([6.5]))
    mean = 0.0
    # (IMEP measured in cycle k, the request for k + 1); the error of k is the request for k minus its IMEP
    for request, (imep, request_next) in zip((6.5, 6.5, 7.0, 7.0), ((6.0, 6.5), (6.2, 7.0), (6.4, 7.0), (7.0, 7.0))):
        mean += (request - imep - mean) / ERROR_MEAN_CYCLES
        assert observe(imep, request_next) == pytest.approx(mean / scale, rel=1e-12)
    builder.reset(np.array([[6.0, 500.0, 0.3, 5.0]]), np.array([6.5]))
    assert observe(6.0, 6.5) == pytest.approx(0.5 / ERROR_MEAN_CYCLES / scale, rel=1e-12)   # the old mean is gone


def test_the_applied_actuation_is_observed_scaled_onto_its_bounds():
    builder = ObservationBuilder(augment=False)
    cycle = np.array([[6.0, 500.0, 0.3, 5.0]])
    builder.reset(cycle, np.array([6.5]))
    observation = builder.observe(cycle, np.array([6.5]), applied=np.array([[0.17, 1400.0, 0.0, 3.0]]))[0]
    np.testing.assert_allclose(observation[8:12], [-1.0, 1.0, 0.0, 0.2], rtol=1e-12, atol=1e-12)
    offset, scale = observation_scaling(augment=False)
    np.testing.assert_allclose((np.array([0.17, 1400.0, 0.0, 3.0]) - offset[8:12]) / scale[8:12],
                               [-1.0, 1.0, 0.0, 0.2], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="reads the applied actuation"):
        builder.observe(cycle, np.array([6.5]))


def test_an_unknown_layout_is_refused_by_name():
    with pytest.raises(ValueError, match="layout 'papers' is not one of paper, rate_aware"):
        ObservationBuilder(layout="papers")
    with pytest.raises(ValueError, match="none of the layouts"):
        layout_of(("imep", "nox"))


def test_entries_are_scaled_measurements_changes_and_references():
    builder = ObservationBuilder(augment=False, layout="paper")
    before, now = np.array([[6.0, 500.0, 0.3, 5.0]]), np.array([[6.4, 560.0, 0.2, 6.0]])
    builder.reset(before, np.array([6.8]))
    observation = builder.observe(now, np.array([7.2]))[0]
    imep, nox, mprr = output("imep"), output("nox"), output("mprr")
    expected = [(6.4 - imep.scale_mean) / imep.scale_std, (560.0 - nox.scale_mean) / nox.scale_std,
                (6.0 - mprr.scale_mean) / mprr.scale_std,
                DIFFERENCE_GAIN * 0.4 / imep.scale_std, DIFFERENCE_GAIN * 60.0 / nox.scale_std,
                (7.2 - imep.scale_mean) / imep.scale_std, (6.8 - imep.scale_mean) / imep.scale_std,
                DIFFERENCE_GAIN * (6.8 - 6.4) / imep.scale_std]
    np.testing.assert_allclose(observation, expected, rtol=1e-12, atol=1e-15)
    offset, scale = observation_scaling(augment=False, layout="paper")
    raw = [6.4, 560.0, 6.0, 0.4, 60.0, 7.2, 6.8, 0.4]
    np.testing.assert_allclose(observation, (np.array(raw) - offset) / scale, rtol=1e-12, atol=1e-15)


def test_the_builder_remembers_the_last_cycle_and_reset_shows_no_change():
    builder = ObservationBuilder(augment=False, layout="paper")
    first, second = np.array([[6.0, 500.0, 0.3, 5.0]]), np.array([[6.5, 530.0, 0.3, 5.5]])
    builder.reset(first, np.array([6.6]))
    at_reset = builder.observe(first, np.array([6.6]))[0]
    assert at_reset[3:5] == pytest.approx(0.0, abs=1e-12) and at_reset[5] == at_reset[6]
    after = builder.observe(second, np.array([7.0]))[0]
    reference_scaled = (np.array([7.0, 6.6]) - output("imep").scale_mean) / output("imep").scale_std
    np.testing.assert_allclose(after[5:7], reference_scaled, rtol=1e-12)
    assert after[3] == pytest.approx(DIFFERENCE_GAIN * 0.5 / output("imep").scale_std)


def test_batched_engines_are_observed_as_each_alone():
    rng = np.random.default_rng(1)
    cycles = rng.uniform([4, 300, 0.1, 2], [9, 900, 0.6, 9], size=(4, 3, 4))   # cycle, engine, output
    references = rng.uniform(4.5, 8.8, size=(4, 3))
    hidden = rng.uniform(-1, 1, size=(4, 3, 8))
    applied = rng.uniform([0.2, 500, -5, 2], [0.45, 1300, 5, 3.8], size=(4, 3, 4))
    batch = ObservationBuilder(n=3)
    singles = [ObservationBuilder(n=1) for _ in range(3)]
    batch.reset(cycles[0], references[0])
    for i, single in enumerate(singles):
        single.reset(cycles[0, i:i + 1], references[0, i:i + 1])
    for k in range(1, 4):
        observed = batch.observe(cycles[k], references[k], hidden[k], applied[k])
        for i, single in enumerate(singles):
            np.testing.assert_allclose(observed[i], single.observe(cycles[k, i:i + 1], references[k, i:i + 1],
                                                                   hidden[k, i:i + 1], applied[k, i:i + 1])[0],
                                       rtol=1e-12)


def test_each_observation_is_a_new_array():
    builder = ObservationBuilder(augment=False, layout="paper")
    cycle = np.array([[6.0, 500.0, 0.3, 5.0]])
    builder.reset(cycle, np.array([6.5]))
    first = builder.observe(cycle, np.array([6.5]))
    second = builder.observe(cycle + 1.0, np.array([7.0]))
    assert not np.shares_memory(first, second)
    assert first[0, 0] != second[0, 0]


@pytest.mark.parametrize(("augment", "hidden", "message"), [
    (True, None, "needed with state augmentation and only then: augment=True, hidden missing"),
    (False, np.zeros((1, 8)), "augment=False, hidden given"),
])
def test_the_hidden_state_goes_with_augmentation(augment, hidden, message):
    builder = ObservationBuilder(augment=augment, layout="paper")
    builder.reset(np.ones((1, 4)), np.ones(1))
    with pytest.raises(ValueError, match=message):
        builder.observe(np.ones((1, 4)), np.ones(1), hidden)


def test_the_observer_is_fed_the_applied_actuation_and_the_imep_measured_before(plant):
    observer = GruObserver(plant, n=1)
    applied = BASE_CALIBRATION[None, :]
    observer.resync(applied, np.array([6.4]))
    hidden_before = observer.hidden.copy()
    changed = applied + [[0.01, 5.0, 0.5, 0.1]]
    observer.step(changed, np.array([6.9]))
    prediction, hidden = plant.step(changed, np.array([6.4]), hidden_before)
    np.testing.assert_array_equal(observer.hidden, hidden)
    np.testing.assert_array_equal(observer.prediction, prediction)
    np.testing.assert_array_equal(observer.imep_prev, [6.9])
    candidate = changed + [[0.0, 0.0, 1.0, 0.0]]
    np.testing.assert_array_equal(observer.predict(candidate), plant.step(candidate, np.array([6.9]), hidden)[0])
    np.testing.assert_array_equal(observer.hidden, hidden)     # predicting does not advance


def test_resync_holds_the_measured_cycle_from_the_zero_state(plant):
    observer = GruObserver(plant, n=2)
    applied = np.array([BASE_CALIBRATION, BASE_CALIBRATION + [0.05, 0.0, 2.0, -0.3]])
    measured_imep = np.array([6.5, 7.5])
    observer.resync(applied, measured_imep, cycles=5)
    hidden = plant.initial_state(2)
    for _ in range(5):
        _, hidden = plant.step(applied, measured_imep, hidden)
    np.testing.assert_array_equal(observer.hidden, hidden)
    np.testing.assert_array_equal(observer.imep_prev, measured_imep)
    with pytest.raises(ValueError, match="at least 1 cycle"):
        observer.resync(applied, measured_imep, cycles=0)
