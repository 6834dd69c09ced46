"""Fitting and evaluating the virtual engine on Test_502, and the ``h2df engine`` commands."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from h2df_plant.virtual_engine import DEFAULT_PARAMS_FILE, VirtualEngineParams, default_params, open_loop

from h2df_training import cli
from h2df_training.data_files import TEST_502
from h2df_training.data_import import import_test_file
from h2df_training.dataset import split_chronological
from h2df_training.engine_data import AlignedCycles, as_cycles
from h2df_training.engine_fit import FitConfig, fit_engine, run_open_loop
from h2df_training.metrics import fit_metrics

FIDELITY_GOAL_RMSPE = 8.0
"""The virtual engine's fidelity goal on Test_502's last 5 %, per output (docs/virtual_engine.md)."""


def _first(aligned: AlignedCycles, n: int) -> AlignedCycles:
    """The first ``n`` samples of a logged test."""
    return AlignedCycles(**{f.name: getattr(aligned, f.name)[:n] for f in dataclasses.fields(aligned)})


@pytest.mark.slow
def test_a_small_fit_beats_a_constant_on_held_back_cycles(test_502):
    part = _first(test_502, 3000)
    config = FitConfig(max_evaluations=8, joint_refinement=False, nox_delays=(4,), soot_delays=(3,))
    params, stages = fit_engine(part, config)
    assert set(stages) == {"fuel map", "efficiency", "phasing", "knock", "MPRR", "NOx", "soot"}

    train, val, test = split_chronological(as_cycles(part))
    simulated, _ = open_loop(params, part.actuation)
    held_back = simulated[len(train):]
    measured = part.outputs[len(train):]
    constant = np.sqrt(np.mean((measured - train.outputs.mean(axis=0)) ** 2, axis=0))
    fitted = np.sqrt(np.mean((held_back - measured) ** 2, axis=0))
    assert np.all(fitted < constant), f"RMSE fitted {fitted} against the training mean's {constant}"


@pytest.mark.slow
def test_sensor_dropouts_are_left_out_of_the_fit_and_its_metrics(test_502):
    """NOx, soot, IMEP and CA50 not measured in some cycles (NaN, as a dropped CAN message logs): the fit runs on
    what was measured, its variability is finite, and the metrics leave the unmeasured cycles out."""
    part = _first(test_502, 3000)
    outputs, ca50 = part.outputs.copy(), part.ca50_deg.copy()
    outputs[500:520, 1] = outputs[700, 2] = outputs[900, 0] = outputs[2900:2910, 1] = np.nan
    ca50[1200:1210] = np.nan
    part = dataclasses.replace(part, outputs=outputs, ca50_deg=ca50)
    config = FitConfig(max_evaluations=8, joint_refinement=False, nox_delays=(4,), soot_delays=(3,))
    params, stages = fit_engine(part, config)
    assert all(np.isfinite(rms) and rms < 1.0 for rms in stages.values()), stages
    assert np.all(np.isfinite(params.variability_rel)) and np.all(np.abs(params.variability_autocorrelation) < 1)

    train, _, _ = split_chronological(as_cycles(part))
    simulated, _ = open_loop(params, part.actuation)
    metrics = fit_metrics(simulated[len(train):], outputs[len(train):], np.ones(4))
    measured = np.isfinite(outputs[len(train):, 1])
    assert metrics["nox"]["rmse"] == pytest.approx(np.sqrt(np.mean((simulated[len(train):, 1] - outputs[len(train):, 1])
                                                                   [measured] ** 2)))
    assert all(np.isfinite(m["rmse"]) and m["r2"] > -1.0 for m in metrics.values()), metrics


def test_a_logged_test_with_an_actuation_that_is_not_a_number_is_refused_naming_its_row(test_502):
    part = _first(test_502, 3000)
    actuation = part.actuation.copy()
    actuation[1000, 3] = np.nan
    with pytest.raises(ValueError, match=rf"row {part.row[1000]} of the logged test \(and 0 more of its training "
                                         r"part\) has an actuation that is not a number"):
        fit_engine(dataclasses.replace(part, actuation=actuation), FitConfig(max_evaluations=1))


def test_shipped_params_meet_the_fidelity_goal_on_the_test_part(test_502):
    cycles = as_cycles(test_502)
    train, val, test = split_chronological(cycles)
    run = run_open_loop(default_params(), cycles.actuation, len(train) + len(val), len(cycles))
    metrics = fit_metrics(run.deterministic, test.outputs, np.ptp(train.outputs, axis=0))
    rmspe = {name: m["rmspe"] for name, m in metrics.items()}
    assert all(value <= FIDELITY_GOAL_RMSPE for value in rmspe.values()), rmspe


def test_eval_on_the_test_file_writes_metrics_and_plot(engine_data_dir, tmp_path, capsys):
    out = tmp_path / "eval" / "engine.json"
    assert cli.main(["engine", "eval", "--data-file", str(engine_data_dir / TEST_502), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["samples"] == 1245 and result["split"] == "test"
    assert set(result["deterministic"]) == {"imep", "nox", "soot", "mprr"}
    assert all(m["rmspe"] <= FIDELITY_GOAL_RMSPE for m in result["deterministic"].values())
    assert result["h2_energy_share_pct_rmse"] < 2.0 and result["ca50_deg_rmse"] < 3.0
    assert (out.parent / result["plot"]).stat().st_size > 10_000
    assert "variability off" in result["method"]
    assert "RMSPE" in capsys.readouterr().out


def test_eval_reads_a_bag_of_engine_cycles(engine_data_dir, tmp_path):
    bag = tmp_path / "bag"
    import_test_file(engine_data_dir / TEST_502, bag, limit=1500)
    out = tmp_path / "engine.json"
    assert cli.main(["engine", "eval", "--data", str(bag), "--split", "all", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["samples"] == 1499   # the first message of a bag has no previous cycle
    assert all(np.isfinite(m["rmse"]) for m in result["with_variability"].values())


def test_eval_says_what_is_wrong_with_a_params_file(engine_data_dir, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("[]")
    status = cli.main(["engine", "eval", "--data-file", str(engine_data_dir / TEST_502), "--params", str(bad),
                       "--json", str(tmp_path / "out.json")])
    assert status == 2
    assert "expected 'h2df-virtual-engine-params/1'" in capsys.readouterr().err


def test_fit_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "params.json"
    out.write_text("{}")
    assert cli.main(["engine", "fit", "--out", str(out)]) == 2
    assert "never overwritten" in capsys.readouterr().err


def test_shipped_params_carry_their_provenance():
    provenance = json.loads(DEFAULT_PARAMS_FILE.read_text())["provenance"]
    assert TEST_502 in provenance["data_sha256"]
    assert provenance["test_metrics_deterministic"]["nox"]["rmspe"] <= FIDELITY_GOAL_RMSPE
    assert VirtualEngineParams.load(DEFAULT_PARAMS_FILE) == default_params()
