"""``h2df agent validate --controller cascade`` runs the node graph's agent and selector cores on validation's closed
loop and records each cycle's source, and ``h2df agent compare`` writes one table and the plots of PPO, TD3, the
cascade and the NMPC on the same load cycle and plant."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from h2df_agent.agent_core import AgentCore, PolicyController, shipped_policy
from h2df_agent.fallback_map import load_fallback_map
from h2df_agent.policy import load_policy
from h2df_agent.selector import EngineInput, Selector, SelectorConfig
from h2df_common import signals
from h2df_common.bag import read_messages
from h2df_plant.gru import load_plant
from h2df_common.topics import ACTUATION_TOPIC, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC

from h2df_training import cli
from h2df_training.comparison import COLUMNS, CONTROLLERS, cascade_goals

CYCLES = 80


@pytest.fixture
def short_config(tmp_path):
    """A validation config file: the first CYCLES cycles of the generated load cycle."""
    path = tmp_path / "validation.yaml"
    path.write_text(f"n_cycles: {CYCLES}\n")
    return path


@pytest.fixture
def cascade_run(plant_dir, short_config, tmp_path):
    """A cascade validation run directory on the shipped plant, and its metrics."""
    run_dir = tmp_path / "cascade"
    status = cli.main(["agent", "validate", "--controller", "cascade", "--plant", str(plant_dir),
                       "--config", str(short_config), "--out", str(run_dir)])
    assert status == 0
    return run_dir, json.loads((run_dir / "metrics.json").read_text())


def test_cascade_run_records_the_source_of_every_cycle(cascade_run):
    run_dir, metrics = cascade_run
    assert metrics["controller"] == "cascade" and metrics["cycles"] == CYCLES
    actuations = [m for _, _, m in read_messages(run_dir / "bag", [ACTUATION_TOPIC])]
    assert [a.cycle for a in actuations] == list(range(1, CYCLES + 1))
    chosen = [a.agent if a.source == a.SOURCE_AGENT else "fallback" for a in actuations]
    shares = metrics["cascade"]["share_per_source"]
    assert sum(shares.values()) == pytest.approx(1.0)
    assert shares == {source: chosen.count(source) / CYCLES for source in set(chosen)}
    assert set(chosen) <= {"ppo", "td3", "ppo_h2", "fallback"}
    assert set(metrics["cascade"]["candidate_compute_time_us"]) == {"ppo", "td3", "ppo_h2"}
    assert (run_dir / "validation.png").stat().st_size > 0


def test_cascade_applies_what_the_selector_core_decides_from_the_recorded_cycles(cascade_run, plant_dir):
    """Engine cycle k and the request for k+1 from the bag, through fresh agent and selector cores, give the
    bag's actuation for k+1 and its source: validation wires the cores as the node graph does."""
    run_dir, _ = cascade_run
    by_topic = {topic: [] for topic in (ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, ACTUATION_TOPIC)}
    for topic, _, message in read_messages(run_dir / "bag", by_topic):
        by_topic[topic].append(message)
    cycles, requests = by_topic[ENGINE_CYCLE_TOPIC], {r.cycle: r.imep_ref_bar for r in by_topic[REFERENCE_TOPIC]}
    config = SelectorConfig()
    agents = {name: AgentCore(PolicyController(load_policy(shipped_policy(name)))) for name in config.agents}
    selector = Selector(config, load_plant(plant_dir), load_fallback_map())
    for engine, actuation in zip(cycles[:-1], by_topic[ACTUATION_TOPIC]):
        k = engine.cycle
        outputs = np.array([getattr(engine, f) for f in signals.OUTPUT_FIELDS])
        applied = np.array([getattr(engine, f) for f in signals.ACTUATOR_FIELDS])
        candidates = {}
        for name, agent in agents.items():
            agent.on_engine_cycle(k, outputs, applied)
            candidates[name] = agent.on_reference(k + 1, requests[k + 1]).actuation
        decision = selector.decide(EngineInput(k, outputs, applied), requests[k + 1], candidates)
        assert (actuation.cycle, actuation.source, actuation.agent) == (k + 1, decision.source, decision.agent)
        np.testing.assert_allclose([getattr(actuation, f) for f in signals.ACTUATOR_FIELDS], decision.actuation,
                                   rtol=0, atol=1e-9)


@pytest.mark.parametrize("arguments, message", [
    (["--policy", "p"], "cascade over the shipped policies, not a policy: leave out --policy"),
    (["--nmpc-config", "n.yaml"], "use it with --controller mpc"),
])
def test_cascade_refuses_options_of_other_controllers(plant_dir, tmp_path, capsys, arguments, message):
    status = cli.main(["agent", "validate", "--controller", "cascade", "--plant", str(plant_dir),
                       "--out", str(tmp_path / "run"), *arguments])
    assert status == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["shipped", "virtual"])
def test_compare_writes_one_table_and_the_plots(plant, plant_dir, short_config, tmp_path, capsys):
    plant_arg = str(plant_dir) if plant == "shipped" else "virtual"
    run_dir = tmp_path / "compare"
    status = cli.main(["agent", "compare", "--plant", plant_arg, "--config", str(short_config), "--out", str(run_dir)])
    assert status == 0
    comparison = json.loads((run_dir / "comparison.json").read_text())
    assert comparison["cycles"] == CYCLES and list(comparison["controllers"]) == list(CONTROLLERS)
    modelled_by_virtual_only = {"h2_energy_share_pct_mean", "diesel_mg_per_cycle", "h2_mg_per_cycle"}
    for name, row in comparison["controllers"].items():
        assert set(row) == {c.key for c in COLUMNS}
        for key, value in row.items():
            metrics = json.loads((run_dir / name / "metrics.json").read_text())
            if plant == "shipped" and key in modelled_by_virtual_only:
                assert value is None, (name, key)
            elif key.startswith("imep_rmse_") and key.endswith("_bar") and key[10:] in metrics["cycles_by_band"]:
                band = key[10:]   # a load band the short cycle never requests has no RMSE
                assert (value is None) == (metrics["cycles_by_band"][band] == 0), (name, key)
            else:
                assert math.isfinite(value), (name, key)
        assert row["imep_rmse_bar"] == metrics["imep_rmse_bar"]
        assert row["doi_h2_change_ms"] == metrics["actuator_travel"]["doi_h2"]["mean_abs_change_per_cycle"]
        assert (row["variability_floor_bar"] == 0.0) == (plant == "shipped")   # the GRU has no variability
    assert set(comparison["cascade_goals"]) == {
        "imep_rmse_at_most_the_nmpcs", "steady_state_rmse_within_its_limit", "at_most_the_best_member_plus_0_01_bar",
        "doi_h2_change_at_most_0_03_ms", "zero_cycles_above_a_hard_limit"}
    table = (run_dir / "comparison.md").read_text()
    assert table in capsys.readouterr().out
    rows = [line.split("|")[1].strip() for line in table.splitlines() if line.startswith("| ")]
    # the tracking table, then the rest
    assert rows == ["controller", "PPO", "TD3", "PPO-H2", "cascade (PPO, TD3, PPO-H2)", "GRU NMPC"] * 2
    for png in ("comparison_imep.png", "comparison_limits.png"):
        assert (run_dir / png).stat().st_size > 0


@pytest.mark.slow
def test_compare_on_a_load_cycle_that_never_holds_judges_no_steady_state(tmp_path, capsys):
    """A cycle whose request moves every cycle (a ramp) has no steady state: the comparison is still written, its
    steady-state goal left unjudged, on the engine with variability as on one without."""
    ramp = tmp_path / "ramp.csv"
    ramp.write_text("imep_ref_bar\n" + "".join(f"{value:.4f}\n" for value in np.linspace(4.0, 7.0, 60)))
    run_dir = tmp_path / "compare"
    status = cli.main(["agent", "compare", "--plant", "virtual", "--reference", str(ramp), "--out", str(run_dir)])
    assert status == 0
    comparison = json.loads((run_dir / "comparison.json").read_text())
    assert comparison["cycles"] == 60
    assert comparison["controllers"]["cascade"]["imep_rmse_steady_bar"] is None
    assert comparison["cascade_goals"]["steady_state_rmse_within_its_limit"] is None
    assert "steady state rmse within its limit: not judged" in capsys.readouterr().out


@pytest.mark.parametrize("floor_bar", [0.0, 0.2])   # the GRU plant's (none) and the virtual engine's variability
def test_the_steady_state_goal_is_judged_against_its_limit_only_where_there_was_a_steady_state(floor_bar):
    row = {column.key: 0.1 for column in COLUMNS} | {"variability_floor_bar": floor_bar,
                                                     "variability_floor_steady_bar": floor_bar,
                                                     "cycles_above_hard": 0, "doi_h2_change_ms": 0.01}
    rows = {name: dict(row) for name in CONTROLLERS}
    limit = 1.25 * floor_bar if floor_bar else 0.06
    for steady_rmse, met in ((limit - 0.01, True), (limit + 0.01, False), (None, None)):
        rows["cascade"]["imep_rmse_steady_bar"] = steady_rmse
        goals = cascade_goals(rows)
        assert goals["steady_state_rmse_within_its_limit"] is met, steady_rmse
        assert goals["imep_rmse_at_most_the_nmpcs"] and goals["zero_cycles_above_a_hard_limit"]


def test_compare_never_overwrites_a_run_directory(plant_dir, tmp_path, capsys):
    (tmp_path / "compare").mkdir()
    status = cli.main(["agent", "compare", "--plant", str(plant_dir), "--out", str(tmp_path / "compare")])
    assert status == 2
    assert "never overwritten" in capsys.readouterr().err
