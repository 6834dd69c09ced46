"""The fallback map: interpolation inside the actuator bounds, the checked artifact, the shipped map's recorded
verification against the shipped plant, and `h2df agent fit-fallback` on the real engine data."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from h2df_agent.fallback_map import (ACTUATION_KEY, DEFAULT_FALLBACK_MAP_DIR, KNOTS_KEY, FallbackMap, FallbackMapError,
                                     fallback_map_spec, load_fallback_map, save_fallback_map)
from h2df_agent.policy import plant_sha256
from h2df_agent.selector import output_ceiling
from h2df_common import signals
from h2df_common.artifact import SPEC_FILE, WEIGHTS_FILE
from h2df_plant.gru import load_plant

from h2df_training.cli import main as h2df
from h2df_training.data_files import TEST_502
from h2df_training.data_import import import_test_file
from h2df_training.fallback_fit import FallbackFitConfig, FitData, settled, steady_state, within_reach


@pytest.fixture(scope="module")
def shipped():
    return load_fallback_map()


def two_knot_map(knots=(4.0, 8.0), actuation=(signals.ACTUATOR_LOWER, signals.ACTUATOR_UPPER)) -> FallbackMap:
    spec = fallback_map_spec(len(knots), 0.1, {"path": "", "sha256": ""}, {}, {}, {})
    return FallbackMap({KNOTS_KEY: np.array(knots), ACTUATION_KEY: np.array(actuation)}, spec)


def test_the_map_interpolates_between_knots_and_holds_beyond_them():
    fallback = two_knot_map()
    np.testing.assert_allclose(fallback.actuation(4.0), signals.ACTUATOR_LOWER)
    np.testing.assert_allclose(fallback.actuation(6.0), (signals.ACTUATOR_LOWER + signals.ACTUATOR_UPPER) / 2)
    np.testing.assert_allclose(fallback.actuation(1.0), signals.ACTUATOR_LOWER)
    np.testing.assert_allclose(fallback.actuation(12.0), signals.ACTUATOR_UPPER)
    assert fallback.actuation(np.array([3.0, 5.0, 9.0])).shape == (3, 4)
    with pytest.raises(ValueError, match="needs a finite load request"):
        fallback.actuation(float("nan"))


def test_the_shipped_map_stays_inside_the_bounds_for_any_request(shipped):
    requests = np.linspace(-5.0, 20.0, 2001)
    u = shipped.actuation(requests)
    assert np.all((u >= signals.ACTUATOR_LOWER) & (u <= signals.ACTUATOR_UPPER))
    assert np.all(np.diff(shipped.knots) > 0)


def test_the_shipped_map_is_verified_with_the_shipped_plant(shipped, plant_dir):
    """What the spec records is what the shipped plant does: every knot and midpoint safe with the margin."""
    spec = shipped.spec
    assert spec["plant"]["sha256"] == plant_sha256(plant_dir)
    verification = spec["verification"]
    assert verification["summary"]["all_safe"]
    records = verification["knots"] + verification["between_knots"]
    requests = np.array([r["imep_ref_bar"] for r in records])
    outputs, _ = steady_state(load_plant(plant_dir), shipped.actuation(requests), requests,
                              spec["fit"]["config"]["steady_cycles"])
    assert np.all(outputs <= output_ceiling(spec["margin"]))
    np.testing.assert_allclose(outputs[:, 0] - requests, [r["imep_error_bar"] for r in records], atol=1e-9)
    # Inside the load range of the generated references (4.5 to 8.8 bar) the request is met within 0.05 bar
    # at every knot.
    inside = [r for r in verification["knots"] if 4.5 <= r["imep_ref_bar"] <= 8.8]
    assert inside and all(abs(r["imep_error_bar"]) <= 0.05 for r in inside)


@pytest.mark.parametrize(("damage", "message"), [
    (lambda w, s: w.update({KNOTS_KEY: w[KNOTS_KEY][::-1].copy()}), "not strictly increasing"),
    (lambda w, s: w[ACTUATION_KEY].__setitem__((0, 0), 9.0), "outside the actuator bounds"),
    (lambda w, s: w[ACTUATION_KEY].__setitem__((1, 2), np.nan), "non-finite values"),
    (lambda w, s: w.pop(ACTUATION_KEY), "missing"),
    (lambda w, s: s.update(knots=3), r"has shape \(\d+,\), expected \(3,\)"),
    (lambda w, s: s.update(format="h2df-policy"), "is this an h2df fallback map"),
    (lambda w, s: s.update(margin=1.5), r"expected a number in \[0, 1\)"),
    (lambda w, s: s["actuators"][0].update(upper=0.6), "a map fitted for other bounds"),
])
def test_a_damaged_artifact_is_refused_saying_what_is_wrong(shipped, tmp_path, damage, message):
    weights = {KNOTS_KEY: shipped.knots.copy(), ACTUATION_KEY: shipped.actuation_at_knots.copy()}
    spec = json.loads(json.dumps(shipped.spec))
    damage(weights, spec)
    path = tmp_path / "map"
    path.mkdir()
    np.savez(path / WEIGHTS_FILE, **weights)
    (path / SPEC_FILE).write_text(json.dumps(spec))
    with pytest.raises(FallbackMapError, match=message):
        load_fallback_map(path)


def test_a_missing_artifact_and_overwriting_are_refused(shipped, tmp_path):
    with pytest.raises(FallbackMapError, match="no fallback map artifact there"):
        load_fallback_map(tmp_path / "absent")
    target = tmp_path / "copy"
    shutil.copytree(DEFAULT_FALLBACK_MAP_DIR, target)
    with pytest.raises(FileExistsError, match="never overwritten"):
        save_fallback_map(target, {KNOTS_KEY: shipped.knots, ACTUATION_KEY: shipped.actuation_at_knots},
                          shipped.spec)


def test_only_a_knot_short_of_its_request_right_above_another_is_left_out():
    tolerance = FallbackFitConfig().reach_tolerance_bar
    errors = [0.0, -2 * tolerance, -2 * tolerance, 0.01, -2 * tolerance, -3 * tolerance, -4 * tolerance]
    kept = within_reach([{"imep_error_bar": e} for e in errors], FallbackFitConfig())
    assert kept.tolist() == [True, True, False, True, True, False, False]


def test_settled_cycles_need_a_steady_actuation_over_consecutive_cycles():
    actuation = np.tile(signals.BASE_CALIBRATION, (12, 1))
    actuation[4, 0] += 0.1                      # a change in cycle 4
    cycle = np.arange(12)
    cycle[9:] += 1                              # a lost cycle before row 9
    data = FitData(actuation, np.zeros((12, 4)), cycle, "")
    assert settled(data, 3, 0.01).tolist() == [False] * 3 + [True] + [False] * 4 + [True, False, False, False]


@pytest.mark.slow
def test_fit_fallback_on_test_502(engine_data_dir, plant_dir, tmp_path, capsys):
    out = tmp_path / "fit"
    assert h2df(["agent", "fit-fallback", "--data", str(engine_data_dir / TEST_502), "--plant", str(plant_dir),
                 "--out", str(out)]) == 0
    assert "all safe: True" in capsys.readouterr().out
    fitted = load_fallback_map(out / "fallback_map")
    assert (out / "fallback_map.png").is_file() and (out / "config.json").is_file()
    np.testing.assert_allclose(fitted.actuation_at_knots, load_fallback_map().actuation_at_knots)   # reproducible
    summary = fitted.spec["verification"]["summary"]
    assert summary["all_safe"] and summary["knots_rms_imep_error_bar"] < 0.1
    assert all(margin >= FallbackFitConfig().margin for margin in summary["min_margin_to_hard"].values())


@pytest.mark.slow
def test_fit_fallback_reads_an_imported_bag(engine_data_dir, plant_dir, tmp_path):
    bag = tmp_path / "bag"
    import_test_file(engine_data_dir / TEST_502, bag, limit=8000)
    config = tmp_path / "fit.yaml"
    config.write_text("min_cycles_per_bin: 30\n")
    out = tmp_path / "fit"
    assert h2df(["agent", "fit-fallback", "--data", str(bag), "--config", str(config), "--out", str(out)]) == 0
    fitted = load_fallback_map(out / "fallback_map")
    assert fitted.spec["fit"]["config"]["min_cycles_per_bin"] == 30
    assert fitted.spec["verification"]["summary"]["all_safe"]


@pytest.mark.parametrize(("arguments", "message"), [
    (["--data", "/nonexistent.mat"], "neither a logged test file"),
    (["--data", "{data}", "--plant", "/nonexistent/plant"], "no plant artifact there"),
    (["--data", "{data}", "--out", "{existing}"], "never overwritten"),
])
def test_fit_fallback_errors_say_what_to_do(engine_data_dir, tmp_path, capsys, arguments, message):
    existing = tmp_path / "existing"
    existing.mkdir()
    arguments = [a.format(data=engine_data_dir / TEST_502, existing=existing) for a in arguments]
    if "--out" not in arguments:
        arguments += ["--out", str(tmp_path / "new")]
    assert h2df(["agent", "fit-fallback", *arguments]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_fit_fallback_keeps_the_map_inside_the_bounds_and_the_safe_reach(logged_test_copy, tmp_path, capsys):
    """A log whose hydrogen injector ran past the bound (Test_507 holds 4.5 ms against the bound of 4), and a margin
    that the highest loads of the log cannot keep: the map stays inside the bounds, ends at the first of the knots
    the plant cannot reach safely, and is safe at every knot and midpoint; with them kept it is refused."""
    def h2_beyond_its_bound(signals_):
        signals_["mabx_DOI_H2"] *= 1.25

    data = logged_test_copy(8000, h2_beyond_its_bound)
    config = tmp_path / "fit.yaml"
    config.write_text("min_cycles_per_bin: 30\nmargin: 0.25\n")
    out = tmp_path / "fit"
    assert h2df(["agent", "fit-fallback", "--data", str(data), "--config", str(config), "--out", str(out)]) == 0
    assert "left out, beyond the safe reach: the bins at" in capsys.readouterr().out
    fitted = load_fallback_map(out / "fallback_map")
    assert np.all(signals.clip_to_bounds(fitted.actuation_at_knots) == fitted.actuation_at_knots)
    bins = fitted.spec["fit"]["bins"]
    assert max(b["median_actuation"]["doi_h2_ms"] for b in bins) > signals.actuator("doi_h2").upper
    verification = fitted.spec["verification"]
    assert verification["summary"]["all_safe"]
    knots = verification["knots"]
    assert knots[-1]["imep_error_bar"] < -fitted.spec["fit"]["config"]["reach_tolerance_bar"]
    assert all(k["imep_error_bar"] >= -0.05 for k in knots[:-1])
    assert fitted.spec["fit"]["beyond_reach"] == [b["imep_ref_bar"] for b in bins[len(knots):]] != []
    # with every knot kept, those at the edge are not safe between each other: refused, nothing written
    config.write_text("min_cycles_per_bin: 30\nmargin: 0.25\nreach_tolerance_bar: 100\n")
    assert h2df(["agent", "fit-fallback", "--data", str(data), "--config", str(config), "--out",
                 str(tmp_path / "refused")]) == 2
    assert "x a hard limit at the requests" in capsys.readouterr().err and not (tmp_path / "refused").exists()
