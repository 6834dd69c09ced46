"""``bench/run_all.py --quick`` produces every figure of the benchmark suite: each key, a finite value, its goal,
machine and command, in results.json and in the Markdown table; and ``bench/readme_results.py`` writes a full run's
figures and the comparisons between the README's markers, leaving the rest alone. The values are not checked."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import pathlib
import subprocess
import sys

import pytest
from h2df_agent.selector import SelectorConfig
from h2df_training.comparison import COLUMNS, CONTROLLERS

pytestmark = pytest.mark.graph

BENCH = pathlib.Path(__file__).resolve().parent.parent / "bench"
_spec = importlib.util.spec_from_file_location("readme_results", BENCH / "readme_results.py")
readme_results = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(readme_results)
COMPARISONS, GOALS = readme_results.COMPARISONS, readme_results.GOALS
FIGURES = ("policy_vs_nmpc", "agent_step_vs_nmpc_step", "policy_runtime", "agent_turnaround", "selector_turnaround",
           "loop_latency", "lockstep_relay", "lockstep_gru", "lockstep_mabx", "lockstep_cpu", "lockstep_bridge",
           "env_single", "env_batched", "gru_core_single", "gru_core_batched", "plant_fit_time", "plant_fit_accuracy",
           "sysid", "codec_fuzz")
"""The figures the suite promises (the README's Results)."""


@pytest.fixture(scope="module")
def quick_results(tmp_path_factory):
    """One quick run of the suite: its results.json and results.md."""
    out = tmp_path_factory.mktemp("bench")
    completed = subprocess.run([sys.executable, str(BENCH / "run_all.py"), "--quick", "--out", str(out)],
                               capture_output=True, text=True, timeout=600, env=os.environ)
    assert completed.returncode == 0, completed.stderr[-3000:]
    return json.loads((out / "results.json").read_text()), (out / "results.md").read_text()


@pytest.mark.timeout(600)
def test_quick_run_produces_every_figure(quick_results):
    results, table = quick_results
    assert results["quick"] is True
    assert tuple(results["figures"]) == FIGURES
    for key, figure in results["figures"].items():
        assert math.isfinite(figure["value"]), key
        assert figure["met"] in (True, False, None) and figure["command"] and figure["how"], key
        if figure["how"].startswith("recorded"):
            assert figure["machine"] is None, key
        else:
            assert figure["machine"]["cpus"] >= 1, key
    rows = [line for line in table.splitlines() if line.startswith("| ")][1:]
    assert len(rows) == len(FIGURES)
    assert all(len(row.split(" | ")) == 7 for row in rows)


def test_the_quick_relay_relays_every_cycle_on_every_topic(quick_results):
    results, _ = quick_results
    graph_agents = str(len(SelectorConfig().agents))    # the relay the graph is a ratio to has the graph's agents
    relay = results["details"]["graph"]["relay"]["relay"]["h2df"][graph_agents]   # on the graph's executor
    assert relay["recorded"] == dict.fromkeys(("cycle", "candidate", "actuation"), relay["cycles"])
    assert relay["every_cycle_recorded"] and relay["cycles_per_s"] > 0


def test_the_lockstep_runs_say_where_the_cpu_goes_node_by_node(quick_results):
    results, _ = quick_results
    lockstep = results["details"]["graph"]["lockstep"]
    agents = {f"agent_{name}" for name in SelectorConfig().agents}
    engines = {"gru": {"plant"}, "mabx": {"mabx_bridge", "virtual_mabx"}}
    for plant, run in lockstep.items():
        cpu = run["cpu_ms_per_cycle"]
        assert set(cpu) == {"recorder", "selector", "reference"} | agents | engines[plant], plant
        assert all(ms >= 0.0 for ms in cpu.values()) and run["cpu_ms_per_cycle_total"] > 0.0, plant
        # Every node's waits are counted: each blocks at some point of a lockstep run, when the cycle is elsewhere
        # (not every cycle: the busiest, the selector, often finds its next inputs waiting already).
        waits = run["waits_per_cycle"]
        assert set(waits) == set(cpu), plant
        assert all(count > 0.0 for count in waits.values()), (plant, waits)


@pytest.fixture
def readme(tmp_path):
    """A README with hand-written text around the markers."""
    path = tmp_path / "README.md"
    path.write_text("# h2df\n\n## Results\n\nhand-written before\n\n<!-- results:begin -->\nold figures\n"
                    "<!-- results:end -->\n\nhand-written after\n")
    return path


def comparison_dir(tmp_path: pathlib.Path) -> pathlib.Path:
    """docs/comparison/ with a made-up comparison of each plant and cycle (the figures' values do not matter here)."""
    row = {column.key: 0.2 for column in COLUMNS}
    folder = tmp_path / "comparison"
    for name in COMPARISONS:
        (folder / name).mkdir(parents=True)
        goals = {goal: True for goal in GOALS} | {"doi_h2_change_at_most_0_03_ms": False}
        comparison = {"plant": name, "reference": "generated", "cycles": 5000,
                      "controllers": {controller: dict(row) for controller in CONTROLLERS},
                      "cascade_share_per_source": {"ppo": 0.9, "td3": 0.1}, "cascade_goals": goals}
        (folder / name / "comparison.json").write_text(json.dumps(comparison))
    return folder


def test_readme_results_rewrites_only_between_the_markers(quick_results, readme, tmp_path):
    results, _ = quick_results
    full = tmp_path / "results.json"
    full.write_text(json.dumps({**results, "quick": False}))
    comparison = comparison_dir(pathlib.Path(tmp_path))
    for _ in range(2):   # a second run replaces the first's part
        subprocess.run([sys.executable, str(BENCH / "readme_results.py"), "--results", str(full), "--comparison",
                        str(comparison), "--readme", str(readme)], check=True, capture_output=True, env=os.environ)
    text = readme.read_text()
    assert text.startswith("# h2df\n\n## Results\n\nhand-written before\n\n<!-- results:begin -->")
    assert text.endswith("<!-- results:end -->\n\nhand-written after\n")
    assert "old figures" not in text and text.count("<!-- results:begin -->") == 1
    for figure in results["figures"].values():
        assert figure["figure"] in text
    assert text.count("| cascade (PPO, TD3, PPO-H2) |") == 2 * len(COMPARISONS)   # two tables per comparison
    assert text.count("0.03 ms per cycle: **not met**") == len(COMPARISONS)


def test_readme_results_refuses_a_quick_run(quick_results, readme, tmp_path):
    results, _ = quick_results
    quick = tmp_path / "results.json"
    quick.write_text(json.dumps(results))
    before = readme.read_text()
    completed = subprocess.run([sys.executable, str(BENCH / "readme_results.py"), "--results", str(quick),
                                "--comparison", str(comparison_dir(tmp_path)), "--readme", str(readme)],
                               capture_output=True, text=True, env=os.environ)
    assert completed.returncode != 0 and "--quick run" in completed.stderr
    assert readme.read_text() == before
