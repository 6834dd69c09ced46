"""`h2df report RUN_DIR`: metrics of a small synthetic graph run checked against figures worked out by hand, the
plots, a validation run's bag (the same closed-loop metrics as validation's, its metrics.json kept), a bag torn by a
killed recorder, and run directories that cannot be reported."""

from __future__ import annotations

import json
import math
import re
import shutil
from importlib.resources import files

import pytest
from h2df_plant.bag import BagWriter, message_class
from h2df_plant.topics import (ACTUATION_TOPIC, CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC,
                               MESSAGE_TYPES, REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC)

from h2df_training import cli
from h2df_training.report import report_run

EngineCycle, Actuation, LoadReference, PolicyAction, SelectorStatus = (
    message_class(MESSAGE_TYPES[t]) for t in (ENGINE_CYCLE_TOPIC, ACTUATION_TOPIC, REFERENCE_TOPIC, CANDIDATE_TOPIC,
                                              SELECTOR_STATUS_TOPIC))
Header = message_class("std_msgs/msg/Header")
Time = message_class("builtin_interfaces/msg/Time")
NAN = math.nan


def stamp(us: int) -> Time:
    return Time(sec=us // 1_000_000, nanosec=us % 1_000_000 * 1000)


def header(us: int = 0) -> Header:
    return Header(stamp=stamp(us), frame_id="test")


def engine_cycle(k: int, imep: float, nox: float, doi_main: float, share: float, flags: int = 0) -> EngineCycle:
    return EngineCycle(header=header(), cycle=k, source=EngineCycle.SOURCE_GRU_PLANT, imep_bar=imep, nox_ppm=nox,
                       soot_mg_m3=0.3, mprr_bar_per_deg=4.0, doi_main_ms=doi_main, p2m_us=900.0, soi_main_deg=-3.0,
                       doi_h2_ms=3.0, engine_speed_rpm=1500.0, h2_energy_share_pct=share, ca50_deg=NAN,
                       load_request_valid=False, load_request_imep_bar=NAN, status_flags=flags, safety_stop_flags=0)


def actuation(k: int, source: int, agent: str, flags: int) -> Actuation:
    return Actuation(header=header(), cycle=k, answers_cycle=k - 1, source=source, agent=agent, doi_main_ms=0.3,
                     p2m_us=900.0, soi_main_deg=-3.0, doi_h2_ms=3.0, shield_flags=flags)


def status(k: int, chosen: str, interventions: int, turnaround_us: float) -> SelectorStatus:
    """The selector's status for cycle k; its loop latency is its turnaround + 1,000 us (the agents' part)."""
    return SelectorStatus(header=header(), cycle=k, answers_cycle=k - 1, source=0, chosen=chosen, leader="ppo",
                          reason="test", operating_state="steady", candidates=["ppo", "td3"], rejections=["", ""],
                          predicted_imep_bar=NAN, predicted_nox_ppm=NAN, predicted_soot_mg_m3=NAN,
                          predicted_mprr_bar_per_deg=NAN, shield_flags=0, interventions=interventions,
                          turnaround_us=turnaround_us, loop_latency_us=turnaround_us + 1000.0)


def candidate(k: int, agent: str, received_us: int, turnaround_us: int, compute_us: float) -> PolicyAction:
    return PolicyAction(header=header(received_us + turnaround_us), cycle=k, answers_cycle=k - 1, agent=agent,
                        doi_main_ms=0.3, p2m_us=900.0, soi_main_deg=-3.0, doi_h2_ms=3.0, compute_time_us=compute_us,
                        received_stamp=stamp(received_us))


# A graph run of cycles 0..5 with cycle 3 lost and cycle 2 repeated; the selector commands cycles 1, 2, 4, 5.
SYNTHETIC_RUN = [
    (ENGINE_CYCLE_TOPIC, engine_cycle(0, 5.0, 500.0, 0.37, NAN)),   # the plant's start: before the loop
    (REFERENCE_TOPIC, LoadReference(header=header(), cycle=1, origin=0, imep_ref_bar=6.0)),
    (CANDIDATE_TOPIC, candidate(1, "ppo", 1_000_000, 300, 40.0)),
    (CANDIDATE_TOPIC, candidate(1, "td3", 1_000_000, 800, 90.0)),
    (ACTUATION_TOPIC, actuation(1, Actuation.SOURCE_AGENT, "ppo", Actuation.SHIELD_CLIPPED_BOUNDS)),
    (SELECTOR_STATUS_TOPIC, status(1, "ppo", 1, 500.0)),
    (ENGINE_CYCLE_TOPIC, engine_cycle(1, 6.5, 1300.0, 0.3, 40.0)),
    (REFERENCE_TOPIC, LoadReference(header=header(), cycle=2, origin=0, imep_ref_bar=6.0)),
    (CANDIDATE_TOPIC, candidate(2, "ppo", 2_000_000, 500, 60.0)),
    (ACTUATION_TOPIC, actuation(2, Actuation.SOURCE_AGENT, "td3",
                                Actuation.SHIELD_CLIPPED_BOUNDS | Actuation.SHIELD_RATE_LIMITED)),
    (SELECTOR_STATUS_TOPIC, status(2, "td3", 2, 700.0)),
    (ENGINE_CYCLE_TOPIC, engine_cycle(2, 5.0, 500.0, 0.4, NAN)),
    (ENGINE_CYCLE_TOPIC, engine_cycle(2, 99.0, 9999.0, 0.4, NAN)),   # a repeat: the first one counts
    (REFERENCE_TOPIC, LoadReference(header=header(), cycle=4, origin=0, imep_ref_bar=6.0)),
    (ACTUATION_TOPIC, actuation(4, Actuation.SOURCE_FALLBACK, "", 0)),
    (SELECTOR_STATUS_TOPIC, status(4, "fallback", 0, 900.0)),
    (ENGINE_CYCLE_TOPIC, engine_cycle(4, 6.0, 500.0, 0.3, 50.0, EngineCycle.STATUS_FALLBACK_APPLIED)),
    (REFERENCE_TOPIC, LoadReference(header=header(), cycle=5, origin=0, imep_ref_bar=6.0)),
    (ACTUATION_TOPIC, actuation(5, Actuation.SOURCE_HOLD, "", Actuation.SHIELD_LATE)),
    (SELECTOR_STATUS_TOPIC, status(5, "hold", 1, 1100.0)),
    (ENGINE_CYCLE_TOPIC, engine_cycle(5, 10.5, 1900.0, 0.4, NAN)),
]


def write_bag(path, messages, close: bool = True) -> BagWriter:
    """A bag of ``messages`` (topic, message) in that order, every topic of the graph declared."""
    writer = BagWriter(path)
    writer.open()
    for topic, msgtype in MESSAGE_TYPES.items():
        writer.add_topic(topic, msgtype)
    for i, (topic, message) in enumerate(messages):
        writer.write(topic, (i + 1) * 1_000_000, message)
    if close:
        writer.close()
    return writer


@pytest.fixture
def synthetic_run(tmp_path):
    run_dir = tmp_path / "run"
    write_bag(run_dir / "bag", SYNTHETIC_RUN)
    return run_dir


def test_metrics_of_a_synthetic_run_are_those_worked_out_by_hand(synthetic_run, tmp_path):
    assert cli.main(["report", str(synthetic_run), "--json", str(tmp_path / "copy.json")]) == 0
    m = json.loads((synthetic_run / "metrics.json").read_text())
    assert json.loads((tmp_path / "copy.json").read_text()) == m

    assert (m["engine_cycles"], m["first_cycle"], m["last_cycle"]) == (5, 0, 5)
    assert (m["missing_cycles"], m["missing_cycle_ranges"], m["duplicate_cycles"]) == (1, [[3, 3]], 1)
    assert m["closed_loop_from_cycle"] == 1 and m["cycles"] == 4 and m["tracked_cycles"] == 4
    # IMEP errors against 6.0 bar in cycles 1, 2, 4, 5: 0.5, -1.0, 0.0, 4.5
    assert m["imep_rmse_bar"] == pytest.approx(math.sqrt((0.25 + 1.0 + 0.0 + 20.25) / 4))
    assert m["imep_mean_abs_error_bar"] == pytest.approx(1.5)
    assert m["imep_max_abs_error_bar"] == pytest.approx(4.5)
    assert m["limits"]["nox"]["max"] == 1900.0
    assert m["limits"]["nox"]["mean"] == pytest.approx((1300 + 500 + 500 + 1900) / 4) == m["nox_ppm_mean"]
    assert (m["limits"]["nox"]["cycles_above_soft"], m["limits"]["nox"]["cycles_above_hard"]) == (2, 1)
    assert (m["limits"]["imep"]["cycles_above_soft"], m["limits"]["imep"]["cycles_above_hard"]) == (1, 1)
    assert (m["cycles_above_any_soft_limit"], m["cycles_above_any_hard_limit"]) == (2, 1)
    assert m["fuel"] == pytest.approx({"doi_main_ms_mean": 0.35, "doi_h2_ms_mean": 3.0})
    assert m["h2_energy_share_pct_mean"] == pytest.approx(45.0)   # the finite ones: cycles 1 and 4
    assert m["sources"] == {name: {"cycles": 1, "share": 0.25} for name in ("fallback", "hold", "ppo", "td3")}
    assert m["plant_fallback_cycles"] == 1
    assert m["shield"]["interventions"] == 1 + 2 + 0 + 1
    assert (m["shield"]["cycles_clipped_to_bounds"], m["shield"]["cycles_rate_limited"],
            m["shield"]["cycles_late_rejected"], m["shield"]["cycles_forced"]) == (2, 1, 1, 0)

    ppo, td3 = m["latency"]["agents"]["ppo"], m["latency"]["agents"]["td3"]
    assert ppo["candidates"] == 2 and td3["candidates"] == 1
    assert ppo["turnaround_us"] == pytest.approx({"median": 400.0, "p99": 300 + 0.99 * 200,
                                                  "p99.9": 300 + 0.999 * 200, "max": 500.0})
    assert ppo["compute_time_us"] == pytest.approx({"median": 50.0, "p99": 40 + 0.99 * 20, "p99.9": 40 + 0.999 * 20,
                                                    "max": 60.0})
    assert td3["turnaround_us"] == pytest.approx({"median": 800.0, "p99": 800.0, "p99.9": 800.0, "max": 800.0})
    # four decisions, 500, 700, 900, 1100 us: p99 and p99.9 lie 97 % and 99.7 % of the way from 900 to 1100
    assert m["latency"]["selector_turnaround_us"] == pytest.approx({"median": 800.0, "p99": 900 + 0.97 * 200,
                                                                    "p99.9": 900 + 0.997 * 200, "max": 1100.0})
    assert m["latency"]["loop_latency_us"] == pytest.approx({"median": 1800.0, "p99": 1900 + 0.97 * 200,
                                                             "p99.9": 1900 + 0.997 * 200, "max": 2100.0})


def test_report_draws_the_run_and_its_latencies(synthetic_run):
    report_run(synthetic_run)
    assert (synthetic_run / "report.png").stat().st_size > 0
    assert (synthetic_run / "latency.png").stat().st_size > 0


def test_a_validation_run_reports_as_validation_measured_it_and_keeps_its_metrics(plant_dir, tmp_path):
    from h2df_training.validation import ValidationConfig, validate   # torch and SB3 load only here

    run_dir = tmp_path / "validation"
    shipped_ppo = files("h2df_agent") / "data" / "policies" / "ppo"
    validated = validate(shipped_ppo, plant_dir, "generated", ValidationConfig(n_cycles=120), run_dir, progress=False)
    kept = (run_dir / "metrics.json").read_text()
    assert cli.main(["report", str(run_dir)]) == 2   # validation's metrics.json is not replaced
    assert cli.main(["report", str(run_dir), "--json", str(tmp_path / "report.json")]) == 0
    assert (run_dir / "metrics.json").read_text() == kept and (run_dir / "report.png").is_file()

    reported = json.loads((tmp_path / "report.json").read_text())
    assert reported["closed_loop_from_cycle"] == 1 and reported["missing_cycles"] == 0   # cycle 0: the settled start
    for key in ("cycles", "imep_rmse_bar", "imep_max_abs_error_bar", "imep_mean_abs_error_bar", "limits", "fuel",
                "cycles_above_any_hard_limit", "nox_ppm_mean", "soot_mg_m3_mean", "mprr_bar_per_deg_mean"):
        assert reported[key] == validated[key], key   # the same numbers, through the same function
    assert {k: v for k, v in reported["shield"].items() if k != "interventions"} == validated["shield"]
    assert reported["sources"] == {"ppo": {"cycles": 120, "share": 1.0}}
    assert reported["latency"] == {"agents": None, "selector_turnaround_us": None, "loop_latency_us": None}
    assert reported["shield"]["interventions"] is None and reported["plant_fallback_cycles"] == 0


def test_a_bag_torn_by_a_killed_recorder_is_recovered_and_reported(tmp_path, capsys):
    run_dir = tmp_path / "run"
    writer = write_bag(run_dir / "bag", SYNTHETIC_RUN[:12], close=False)   # up to the first EngineCycle 2
    writer.flush()
    mcap_file = next((run_dir / "bag").glob("*.mcap"))
    first_flush_end = mcap_file.stat().st_size
    for i, (topic, message) in enumerate(SYNTHETIC_RUN[12:]):
        writer.write(topic, (20 + i) * 1_000_000, message)
    writer.flush()
    shutil.copytree(run_dir, tmp_path / "killed")
    writer.close()
    with open(tmp_path / "killed" / "bag" / mcap_file.name, "r+b") as stream:   # killed inside the second flush:
        stream.truncate(first_flush_end + 50)                                   # its chunk is torn

    assert cli.main(["report", str(tmp_path / "killed")]) == 0
    assert "recovered the bag: cut" in capsys.readouterr().out
    metrics = json.loads((tmp_path / "killed" / "metrics.json").read_text())
    assert metrics["recovered_bytes"] > 0 and (metrics["first_cycle"], metrics["last_cycle"]) == (0, 2)


def empty_run(path):
    (path / "run").mkdir()
    return path / "run"


def run_without_engine_cycles(path):
    write_bag(path / "run" / "bag", [(DIAGNOSTICS_TOPIC, message_class(MESSAGE_TYPES[DIAGNOSTICS_TOPIC])(
        header=header(), status=[]))])
    return path / "run"


@pytest.mark.parametrize("make_run_dir, message", [
    (lambda path: path / "nowhere", "is not a run directory: no rosbag2 bag"),
    (empty_run, "is not a run directory: no rosbag2 bag"),
    (run_without_engine_cycles, "holds no h2df_msgs/msg/EngineCycle messages .*nothing to report"),
])
def test_what_cannot_be_reported_exits_2_saying_why(make_run_dir, message, tmp_path, capsys):
    run_dir = make_run_dir(tmp_path)
    assert cli.main(["report", str(run_dir)]) == 2
    error = capsys.readouterr().err
    assert re.search("^h2df report: error: .*" + message, error)
    assert not (run_dir / "metrics.json").exists()
