"""``h2df agent validate``: a closed-loop run over a user's load cycle writes its bag, metrics, config and plot,
the bag holds the run cycle by cycle as the node graph publishes it, and a wrong observer is refused."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest
from h2df_agent.observation import observation_scaling
from h2df_agent.policy import PolicyArtifactError, plant_sha256
from h2df_agent.reference import LoadCycleNote, read_load_cycle_csv
from h2df_common import signals
from h2df_common.bag import read_messages
from h2df_common.topics import ACTUATION_TOPIC, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC
from h2df_plant.virtual_engine import DEFAULT_PARAMS_FILE, VirtualEngineParams

from h2df_training import cli
from h2df_training.agent_train import TrainConfig, make_model
from h2df_training.env import H2dfVecEnv
from h2df_training.policy_export import export_policy
from h2df_training.validation import ValidationConfig, validate

CYCLES = 150
LOAD_CYCLES = pathlib.Path(__file__).resolve().parents[1] / "docs" / "load_cycles"


@pytest.fixture(scope="module")
def policy_dir(plant_dir, tmp_path_factory):
    """An (untrained) PPO policy with state augmentation, exported for the published plant."""
    env = H2dfVecEnv(2, plant_dir)
    model = make_model(TrainConfig(algo="ppo", n_envs=2), env)
    trained_on = {"path": str(plant_dir), "sha256": plant_sha256(plant_dir)}
    return export_policy(model, tmp_path_factory.mktemp("policy") / "policy", env.observation_names,
                         *observation_scaling(True), trained_on, {})


@pytest.fixture
def load_cycle(tmp_path):
    """A CSV load cycle: a step up and a ramp down."""
    reference = np.concatenate([np.full(50, 6.0), np.full(50, 7.5), np.linspace(7.5, 5.0, CYCLES - 100)])
    path = tmp_path / "load_cycle.csv"
    path.write_text("imep_ref_bar\n" + "\n".join(f"{v:.4f}" for v in reference) + "\n")
    return path, np.round(reference, 4)


def test_a_load_cycle_saved_by_a_spreadsheet_reads_as_written(tmp_path):
    """Excel's "CSV UTF-8": a byte-order mark, CRLF line ends; here also a time column and spaces in the header."""
    path = tmp_path / "bench_cycle.csv"
    path.write_bytes("time_s, imep_ref_bar \r\n0.00,5.0\r\n0.08,5.25\r\n0.16,7.5\r\n".encode("utf-8-sig"))
    np.testing.assert_array_equal(read_load_cycle_csv(path), [5.0, 5.25, 7.5])


def test_a_load_cycle_given_at_a_bench_s_rate_is_run_at_its_times(tmp_path):
    """A 1 Hz cycle (``time_s``): 5 bar for a second, a ramp to 7 bar in the next; each engine cycle (0.08 s) gets
    the request at its time, linear between the rows, so the cycle lasts its 2 s, not 3 engine cycles."""
    path = tmp_path / "one_hertz.csv"
    path.write_text("time_s,imep_ref_bar\n0,5.0\n1,5.0\n2,7.0\n")
    reference = read_load_cycle_csv(path)
    assert len(reference) == 26   # 0 to 2 s in steps of 0.08 s
    np.testing.assert_allclose(reference[:13], 5.0)                          # up to 0.96 s
    assert reference[19] == pytest.approx(5.0 + 2.0 * (19 * signals.CYCLE_TIME_S - 1.0))   # on the ramp, 1.52 s
    assert reference[-1] == pytest.approx(7.0)


def test_a_load_cycle_saved_by_a_spreadsheet_with_the_decimal_comma_reads_as_written(tmp_path):
    """A German Excel's "CSV (semicolon separated)": ';' between columns, decimal commas, Windows-1252 (the '°' of
    another column's name is not UTF-8), quoted names; and a tab-separated file with decimal points."""
    path = tmp_path / "pruefstand.csv"
    path.write_bytes('"T_kühl [°C]";"imep_ref_bar"\r\n85,5;5,0\r\n85,6;5,25\r\n85,4;7,5\r\n'.encode("cp1252"))
    np.testing.assert_array_equal(read_load_cycle_csv(path), [5.0, 5.25, 7.5])
    path = tmp_path / "tabs.csv"
    path.write_text("time_s\timep_ref_bar\n0.00\t6.5\n0.08\t6.75\n")
    np.testing.assert_array_equal(read_load_cycle_csv(path), [6.5, 6.75])


def test_a_load_cycle_beyond_the_trained_loads_is_run_with_a_note_saying_how_far(policy_dir, load_cycle, tmp_path):
    """30 cycles at 2 bar and 10 at 9.5: below and above the 3 to 9 bar the shipped policies were trained on; the run
    goes on, with a note. The fixture's cycle (5 to 7.5 bar) has none."""
    beyond = tmp_path / "beyond.csv"
    beyond.write_text("imep_ref_bar\n" + "2.0\n" * 30 + "9.5\n" * 10)
    with pytest.warns(LoadCycleNote) as notes:
        metrics = validate(policy_dir, "virtual", beyond, ValidationConfig(), tmp_path / "beyond", progress=False)
    assert metrics["cycles"] == 40
    assert [str(n.message) for n in notes] == [
        "the load cycle asks for 2.00 to 9.50 bar, 75% of its cycles below and 25% above the 3 to 9 bar the shipped "
        "policies were trained on; near the IMEP limit the selector holds such requests back (docs/selector.md)"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", LoadCycleNote)
        validate(policy_dir, "virtual", load_cycle[0], ValidationConfig(), tmp_path / "within", progress=False)


def test_the_shipped_load_cycles_are_what_their_script_writes_and_read_as_load_cycles(tmp_path):
    """docs/load_cycles/ holds the bench-shaped cycle and the cycles of other shapes as ``bench/make_load_cycles.py``
    writes them (its segments are their source), each a load cycle the reference node and compare read."""
    subprocess.run([sys.executable, str(LOAD_CYCLES.parents[1] / "bench" / "make_load_cycles.py"), "--out-dir",
                    str(tmp_path)], check=True, capture_output=True)
    written = sorted(path.relative_to(tmp_path) for path in tmp_path.rglob("*.csv"))
    assert written == sorted(path.relative_to(LOAD_CYCLES) for path in LOAD_CYCLES.rglob("*.csv"))
    assert len(written) == 7
    for name in written:
        assert (tmp_path / name).read_bytes() == (LOAD_CYCLES / name).read_bytes(), name
        reference = read_load_cycle_csv(LOAD_CYCLES / name)
        assert len(reference) >= 1800 and np.all(reference > 0), name


def test_validation_run_writes_bag_metrics_config_and_plot(plant_dir, policy_dir, load_cycle, tmp_path):
    csv, reference = load_cycle
    run_dir = tmp_path / "run"
    status = cli.main(["agent", "validate", "--policy", str(policy_dir), "--plant", str(plant_dir),
                       "--reference", str(csv), "--json", str(tmp_path / "out.json"), "--out", str(run_dir)])
    assert status == 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert json.loads((tmp_path / "out.json").read_text()) == metrics
    assert (run_dir / "validation.png").stat().st_size > 0
    assert json.loads((run_dir / "config.json").read_text())["reference"] == str(csv)
    assert metrics["cycles"] == CYCLES and metrics["algorithm"] == "ppo" and metrics["augment"] is True
    assert set(metrics["limits"]) == set(signals.OUTPUT_NAMES)

    by_topic = {}
    topics = [ENGINE_CYCLE_TOPIC, ACTUATION_TOPIC, REFERENCE_TOPIC]
    for topic, _, message in read_messages(run_dir / "bag", topics):
        by_topic.setdefault(topic, []).append(message)
    cycles, actuations, references = by_topic[ENGINE_CYCLE_TOPIC], by_topic[ACTUATION_TOPIC], by_topic[REFERENCE_TOPIC]
    assert [c.cycle for c in cycles] == list(range(CYCLES + 1))   # cycle 0 is the settled start
    assert [a.cycle for a in actuations] == list(range(1, CYCLES + 1))
    assert all(a.answers_cycle == a.cycle - 1 and a.agent == "ppo" for a in actuations)
    np.testing.assert_allclose([r.imep_ref_bar for r in references[1:]], reference)
    for a, c in zip(actuations, cycles[1:]):   # each actuation is applied in its cycle
        assert [getattr(a, f) for f in signals.ACTUATOR_FIELDS] == [getattr(c, f) for f in signals.ACTUATOR_FIELDS]

    # The metrics are those of the bag (no noise is added in validation by default).
    imep = np.array([c.imep_bar for c in cycles[1:]])
    assert metrics["imep_rmse_bar"] == pytest.approx(np.sqrt(np.mean((imep - reference) ** 2)))
    assert metrics["imep_max_abs_error_bar"] == pytest.approx(np.max(np.abs(imep - reference)))
    mprr = np.array([c.mprr_bar_per_deg for c in cycles[1:]])
    assert metrics["limits"]["mprr"]["cycles_above_soft"] == np.count_nonzero(mprr > signals.output("mprr").soft_limit)


def test_virtual_engine_run_reports_hydrogen_share_and_fuel_masses(policy_dir, load_cycle, tmp_path):
    csv, _ = load_cycle
    metrics = validate(policy_dir, "virtual", csv, ValidationConfig(), tmp_path / "run", progress=False)
    assert 0.0 < metrics["h2_energy_share_pct_mean"] < 100.0
    assert metrics["fuel"]["diesel_mg_per_cycle"] > 0.0 and metrics["fuel"]["h2_mg_per_cycle"] > 0.0
    cycles = [m for _, _, m in read_messages(tmp_path / "run" / "bag", [ENGINE_CYCLE_TOPIC])]
    assert {c.header.frame_id for c in cycles} == {"virtual_engine"}
    assert np.isfinite([c.h2_energy_share_pct for c in cycles[1:]]).all()


def test_a_virtual_engine_fitted_elsewhere_is_validated_on_by_its_parameter_file(policy_dir, load_cycle, tmp_path,
                                                                                 capsys):
    """``--plant PARAMS.json``: the virtual engine with another fit's parameters (here the shipped ones with twice
    the NOx), e.g. `h2df engine fit` on another logged test; a file that is no parameter file is refused."""
    csv, _ = load_cycle
    params = VirtualEngineParams.load(DEFAULT_PARAMS_FILE)
    other = tmp_path / "other_engine.json"
    dataclasses.replace(params, nox_ref_ppm=2.0 * params.nox_ref_ppm).save(other)
    shipped = validate(policy_dir, "virtual", csv, ValidationConfig(), tmp_path / "shipped", progress=False)
    run_dir = tmp_path / "other"
    assert cli.main(["agent", "validate", "--policy", str(policy_dir), "--plant", str(other), "--reference", str(csv),
                     "--out", str(run_dir)]) == 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["plant"] == str(other) and 0.0 < metrics["h2_energy_share_pct_mean"] < 100.0   # a virtual engine
    assert metrics["nox_ppm_mean"] > 1.5 * shipped["nox_ppm_mean"]                                # this one
    cycles = [m for _, _, m in read_messages(run_dir / "bag", [ENGINE_CYCLE_TOPIC])]
    assert {c.header.frame_id for c in cycles} == {"virtual_engine"}

    not_params = tmp_path / "not_params.json"
    not_params.write_text('{"format": "something else"}')
    assert cli.main(["agent", "validate", "--policy", str(policy_dir), "--plant", str(not_params), "--reference",
                     str(csv), "--out", str(tmp_path / "refused")]) == 2
    assert "not_params.json" in capsys.readouterr().err and not (tmp_path / "refused").exists()


def test_generated_reference_is_the_same_for_every_run(plant_dir, policy_dir, tmp_path):
    config = ValidationConfig(n_cycles=CYCLES)
    first = validate(policy_dir, plant_dir, "generated", config, tmp_path / "a", progress=False)
    second = validate(policy_dir, plant_dir, "generated", config, tmp_path / "b", progress=False)
    assert first["imep_rmse_bar"] == second["imep_rmse_bar"] and first["cycles"] == CYCLES


def test_observer_other_than_the_trained_on_plant_is_refused(plant_dir, policy_dir, tmp_path):
    from h2df_plant.gru import load_plant, save_plant

    other = load_plant(plant_dir)
    weights = {key: value * 1.01 for key, value in other.weights.items()}
    other_dir = save_plant(tmp_path / "other", weights, other.spec)
    with pytest.raises(PolicyArtifactError, match="not the plant the policy was trained on"):
        validate(policy_dir, plant_dir, "generated", ValidationConfig(n_cycles=CYCLES), tmp_path / "run",
                 observer=other_dir)
    assert not (tmp_path / "run").exists()


def test_moved_policy_finds_its_observer_in_the_default_plant_by_hash(plant_dir, policy_dir, tmp_path):
    moved = tmp_path / "moved"
    shutil.copytree(policy_dir, moved)
    spec = json.loads((moved / "spec.json").read_text())
    spec["plant"]["path"] = "/elsewhere/plant_test502"
    (moved / "spec.json").write_text(json.dumps(spec))
    config = ValidationConfig(n_cycles=CYCLES)
    assert validate(moved, plant_dir, "generated", config, tmp_path / "run", progress=False)["cycles"] == CYCLES

    spec["plant"]["sha256"] = "f" * 64
    (moved / "spec.json").write_text(json.dumps(spec))
    with pytest.raises(PolicyArtifactError, match="neither there nor the default plant: give that artifact as the observer"):
        validate(moved, plant_dir, "generated", config, tmp_path / "run2", progress=False)


def test_existing_run_directory_is_not_overwritten(plant_dir, policy_dir, tmp_path):
    (tmp_path / "run").mkdir()
    status = cli.main(["agent", "validate", "--policy", str(policy_dir), "--plant", str(plant_dir),
                       "--out", str(tmp_path / "run")])
    assert status == 2
