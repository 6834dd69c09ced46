"""The GRU NMPC (``h2df_agent.nmpc``): its symbolic GRU is the plant's, a solve keeps the actuator bounds, the rate
limits and the hard output limits, its 3-iteration Gauss-Newton SQP reaches IPOPT's optimum, it tracks a load step
on the shipped plant, and ``h2df agent validate --controller mpc`` writes a run directory."""

from __future__ import annotations

import json

import numpy as np
import pytest
from h2df_agent.nmpc import GruNmpc, NmpcConfig, gru_function
from h2df_common import signals
from h2df_common.bag import read_messages
from h2df_plant.gru import load_plant
from h2df_common.topics import ACTUATION_TOPIC, ENGINE_CYCLE_TOPIC

from h2df_training import cli


@pytest.fixture(scope="module")
def plant(plant_dir):
    return load_plant(plant_dir)


def settled(plant, actuation, cycles: int = 80) -> tuple[np.ndarray, np.ndarray, float]:
    """The plant's outputs after holding ``actuation``, with its hidden state and IMEP, to go on from."""
    hidden, imep = plant.initial_state(), 6.5
    for _ in range(cycles):
        outputs, hidden = plant.step(actuation, imep, hidden)
        imep = outputs[0]
    return outputs, hidden, imep


def closed_loop(plant, nmpc: GruNmpc, start_actuation, reference) -> tuple[np.ndarray, np.ndarray, list]:
    """The NMPC driving the GRU plant over ``reference``: outputs (T, 4), applied actuation (T + 1, 4), results."""
    applied = np.array(start_actuation, dtype=float)
    outputs, hidden, imep = settled(plant, applied)
    all_outputs, all_applied, results = [], [applied], []
    for request in reference:
        result = nmpc.step(outputs, applied, request)
        applied = result.actuation
        outputs, hidden = plant.step(applied, imep, hidden)
        imep = outputs[0]
        all_outputs.append(outputs)
        all_applied.append(applied)
        results.append(result)
    return np.array(all_outputs), np.array(all_applied), results


def test_symbolic_gru_equals_the_numpy_step(plant):
    gru = gru_function(plant)
    rng = np.random.default_rng(7)
    for _ in range(50):
        u = rng.uniform(signals.ACTUATOR_LOWER, signals.ACTUATOR_UPPER) * rng.uniform(0.8, 1.2, 4)
        imep_prev, hidden = rng.uniform(2.0, 11.0), rng.uniform(-1.0, 1.0, plant.hidden_size)
        outputs, hidden_next = plant.step(u, imep_prev, hidden)
        symbolic = gru(u=u, imep_prev=imep_prev, h=hidden)
        np.testing.assert_allclose(np.asarray(symbolic["y"]).ravel(), outputs, rtol=0.0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(symbolic["h_next"]).ravel(), hidden_next, rtol=0.0, atol=1e-9)


@pytest.mark.parametrize("start, reference", [
    (signals.BASE_CALIBRATION, 8.8),                 # a large step up: every rate limit is reached
    (signals.BASE_CALIBRATION, 4.5),                 # a large step down
    ((0.48, 1000.0, 0.0, 3.99), 11.0),               # at two upper bounds, asked for more than the hard limit
    ((0.18, 440.0, -9.9, 1.51), 2.0),                # at the lower bounds, asked for less than they give
])
def test_plan_keeps_the_actuator_bounds_and_rate_limits(plant, start, reference):
    outputs, _, _ = settled(plant, np.array(start))
    result = GruNmpc(plant).step(outputs, np.array(start), reference)
    steps = np.diff(np.vstack([start, result.planned]), axis=0)
    assert np.all(np.abs(steps) <= signals.ACTUATOR_MAX_STEP * (1 + 1e-9))
    assert np.all(result.planned >= signals.ACTUATOR_LOWER - 1e-9)
    assert np.all(result.planned <= signals.ACTUATOR_UPPER + 1e-9)
    # The actuation it gives is what the shield lets through unchanged.
    assert np.all(np.abs(result.actuation - np.array(start)) <= signals.ACTUATOR_MAX_STEP)
    assert np.array_equal(signals.clip_to_bounds(result.actuation), result.actuation)


def test_infeasible_hard_limits_fail_the_solve_but_keep_bounds_and_rate_limits(plant):
    """Settled far above the MPRR limit, no plan within the rate limits gets below it: the solve fails, and the
    actuation it gives still keeps the bounds and rate limits (and moves every actuator towards a lower MPRR)."""
    start = np.array([0.49, 1390.0, 9.9, 3.99])
    outputs, _, _ = settled(plant, start)
    assert outputs[3] > 2 * signals.output("mprr").hard_limit
    result = GruNmpc(plant).step(outputs, start, 8.0)
    assert not result.success
    np.testing.assert_allclose(result.actuation - start, -signals.ACTUATOR_MAX_STEP, rtol=1e-6)
    assert np.array_equal(signals.clip_to_bounds(result.actuation), result.actuation)


def test_hard_output_limits_hold_where_they_bind(plant):
    """Asked for 11 bar with the soft limits made free, it drives IMEP and MPRR onto their hard limits, not over."""
    config = NmpcConfig(slack_linear_weight=0.0, slack_quadratic_weight=1e-6)
    outputs, _, results = closed_loop(plant, GruNmpc(plant, config), (0.42, 1000.0, 2.0, 3.8), np.full(150, 11.0))
    tolerance = 2 * config.tolerance * np.array([o.scale_std for o in signals.OUTPUTS])   # scaled -> message units
    assert np.all(outputs <= signals.OUTPUT_HARD_LIMITS + tolerance)
    assert outputs[:, 0].max() > 9.9   # the IMEP limit binds
    assert all((r.predicted[0] <= signals.OUTPUT_HARD_LIMITS + tolerance).all() for r in results if r.success)


def test_soft_limits_are_traded_against_tracking_at_the_default_weights(plant):
    """Asked for 11 bar: IMEP and MPRR stop at their soft limits; NOx, whose scaled excess costs less, goes above
    its soft limit but stays well below the hard one."""
    outputs, _, _ = closed_loop(plant, GruNmpc(plant), (0.42, 1000.0, 2.0, 3.8), np.full(100, 11.0))
    imep, mprr = signals.OUTPUT_NAMES.index("imep"), signals.OUTPUT_NAMES.index("mprr")
    assert outputs[:, imep].max() == pytest.approx(signals.output("imep").soft_limit, abs=0.01)
    assert outputs[:, mprr].max() == pytest.approx(signals.output("mprr").soft_limit, abs=0.01)
    nox = outputs[:, signals.OUTPUT_NAMES.index("nox")]
    assert signals.output("nox").soft_limit < nox.max() < signals.output("nox").hard_limit - 200.0


@pytest.mark.parametrize("reference", [6.6, 7.5, 5.0, 8.8])
def test_three_sqp_iterations_reach_the_ipopt_optimum(plant, reference):
    outputs, _, _ = settled(plant, signals.BASE_CALIBRATION)
    sqp = GruNmpc(plant).step(outputs, signals.BASE_CALIBRATION, reference)
    ipopt = GruNmpc(plant, NmpcConfig(solver="ipopt", max_iterations=200, tolerance=1e-8)).step(
        outputs, signals.BASE_CALIBRATION, reference)
    assert ipopt.success and sqp.iterations <= 3
    assert sqp.cost == pytest.approx(ipopt.cost, rel=1e-3)
    assert np.all(np.abs(sqp.actuation - ipopt.actuation) <= 0.01 * signals.ACTUATOR_MAX_STEP)


def test_tracks_a_load_step_on_the_shipped_plant(plant):
    reference = np.concatenate([np.full(40, 6.5), np.full(60, 7.8)])
    outputs, _, results = closed_loop(plant, GruNmpc(plant), signals.BASE_CALIBRATION, reference)
    error = np.abs(outputs[:, 0] - reference)
    assert error[40] > 0.5                                       # the step, right after it is asked for
    assert error[60:].max() < 0.2 * error[40]                    # shrinks within 20 cycles
    assert error[80:].mean() < 0.05                              # and settles
    assert all(np.isfinite(r.actuation).all() and r.iterations <= 3 for r in results)


def test_held_reference_equals_the_one_given_for_the_whole_horizon(plant):
    outputs, _, _ = settled(plant, signals.BASE_CALIBRATION)
    held = GruNmpc(plant).step(outputs, signals.BASE_CALIBRATION, 7.5)
    given = GruNmpc(plant).step(outputs, signals.BASE_CALIBRATION, [7.5, 7.5, 7.5])
    np.testing.assert_array_equal(held.actuation, given.actuation)


@pytest.mark.parametrize("measured, reference", [((np.nan, 600.0, 0.3, 5.0), 7.0), ((6.5, 600.0, 0.3, 5.0), np.inf),
                                                 ((6.5, 600.0, 0.3, 5.0), [])])
def test_non_finite_or_missing_input_is_refused(plant, measured, reference):
    with pytest.raises(ValueError, match="drop this cycle and resync"):
        GruNmpc(plant).step(np.array(measured), signals.BASE_CALIBRATION, reference)


@pytest.mark.parametrize("overrides, match", [({"solver": "acados"}, "solver must be one of"),
                                              ({"output_weights": (3.0, 1.0)}, "output_weights needs 4 values"),
                                              ({"increment_weights": (-1.0, 1.0, 1.0, 1.0)}, "not negative"),
                                              ({"horizon": 0}, "at least 1")])
def test_bad_config_is_refused(overrides, match):
    with pytest.raises(ValueError, match=match):
        NmpcConfig(**overrides)


def test_validate_controller_mpc_writes_the_run_directory(plant_dir, tmp_path):
    config = tmp_path / "validation.yaml"
    config.write_text("n_cycles: 60\n")
    run_dir = tmp_path / "run"
    status = cli.main(["agent", "validate", "--controller", "mpc", "--plant", str(plant_dir), "--config", str(config),
                       "--out", str(run_dir)])
    assert status == 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["controller"] == "mpc" and metrics["cycles"] == 60
    assert metrics["compute_time_us"]["median"] > 0 and metrics["compute_time_us"]["p99"] >= \
        metrics["compute_time_us"]["median"]
    assert sum(metrics["mpc"]["statuses"].values()) == 60 and metrics["mpc"]["iterations_max"] <= 3
    assert metrics["shield"]["cycles_clipped_to_bounds"] == metrics["shield"]["cycles_rate_limited"] == 0
    assert (run_dir / "validation.png").stat().st_size > 0
    assert json.loads((run_dir / "config.json").read_text())["nmpc"]["horizon"] == 3
    actuations = [m for _, _, m in read_messages(run_dir / "bag", [ACTUATION_TOPIC])]
    assert [a.cycle for a in actuations] == list(range(1, 61)) and {a.agent for a in actuations} == {"mpc"}
    assert len([m for _, _, m in read_messages(run_dir / "bag", [ENGINE_CYCLE_TOPIC])]) == 61


@pytest.mark.parametrize("arguments, message", [([], "--policy POLICY is needed"),
                                                (["--policy", "p", "--nmpc-config", "n.yaml"], "--controller mpc"),
                                                (["--controller", "mpc", "--policy", "p"], "leave out --policy")])
def test_validate_refuses_mixed_up_controller_options(plant_dir, tmp_path, capsys, arguments, message):
    status = cli.main(["agent", "validate", "--plant", str(plant_dir), "--out", str(tmp_path / "run"), *arguments])
    assert status == 2
    assert message in capsys.readouterr().err
