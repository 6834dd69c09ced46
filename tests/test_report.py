"""`h2df report RUN_DIR`: metrics of a small synthetic graph run checked against figures worked out by hand, the
plots, a validation run's bag (the same closed-loop metrics as validation's, its metrics.json kept), a bag torn by a
killed recorder, and run directories that cannot be reported."""

from __future__ import annotations

import json
import math
import re
import shutil
from importlib.resources import files

import numpy as np
import pytest
from h2df_common.bag import BagWriter
from h2df_common.msgtypes import message_class
from h2df_common.topics import (ACTUATION_TOPIC, CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC,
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


def status(k: int, chosen: str, interventions: int, turnaround_us: float, offered: tuple[bool, bool] = (True, True),
           reference_bar: float = 6.0) -> SelectorStatus:
    """The selector's status for cycle k, ppo's and td3's candidates ``offered``, for request ``reference_bar``; its
    loop latency is its turnaround + 1,000 us (the agents' part)."""
    agent = chosen in ("ppo", "td3")
    return SelectorStatus(header=header(), cycle=k, answers_cycle=k - 1, source=0, chosen=chosen, leader="ppo",
                          reason="test", operating_state="steady", candidates=["ppo", "td3"], rejections=["", ""],
                          offered=np.array(offered), predicted_costs=np.array([1.0, 2.0]),
                          reference_imep_bar=reference_bar,
                          chosen_answers_cycle=k - 1 if agent else 0, chosen_doi_main_ms=0.3 if agent else NAN,
                          chosen_p2m_us=900.0 if agent else NAN, chosen_soi_main_deg=-3.0 if agent else NAN,
                          chosen_doi_h2_ms=3.0 if agent else NAN,
                          predicted_imep_bar=NAN, predicted_nox_ppm=NAN, predicted_soot_mg_m3=NAN,
                          predicted_mprr_bar_per_deg=NAN, shield_flags=0, interventions=interventions,
                          turnaround_us=turnaround_us, loop_latency_us=turnaround_us + 1000.0)


def candidate(k: int, agent: str, received_us: int, turnaround_us: int, compute_us: float) -> PolicyAction:
    return PolicyAction(header=header(received_us + turnaround_us), cycle=k, answers_cycle=k - 1, agent=agent,
                        doi_main_ms=0.3, p2m_us=900.0, soi_main_deg=-3.0, doi_h2_ms=3.0, compute_time_us=compute_us,
                        received_stamp=stamp(received_us))


# A graph run of cycles 0..5 with cycle 3 lost and cycle 2 repeated; the selector commands cycles 1, 2, 4, 5. The bag
# lacks two inputs of decisions: td3's candidate for cycle 2, which the selector chose, and engine cycle 3.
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
    (SELECTOR_STATUS_TOPIC, status(4, "fallback", 0, 900.0, offered=(False, False))),
    (ENGINE_CYCLE_TOPIC, engine_cycle(4, 6.0, 500.0, 0.3, 50.0, EngineCycle.STATUS_FALLBACK_APPLIED)),
    (REFERENCE_TOPIC, LoadReference(header=header(), cycle=5, origin=0, imep_ref_bar=6.0)),
    (ACTUATION_TOPIC, actuation(5, Actuation.SOURCE_HOLD, "", Actuation.SHIELD_LATE)),
    (SELECTOR_STATUS_TOPIC, status(5, "hold", 1, 1100.0, offered=(False, False), reference_bar=NAN)),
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
    assert cli.main(["report", str(synthetic_run), "--json", str(tmp_path / "copy.json")]) == 1   # inputs missing
    m = json.loads((synthetic_run / "metrics.json").read_text())
    assert json.loads((tmp_path / "copy.json").read_text()) == m

    assert (m["engine_cycles"], m["first_cycle"], m["last_cycle"]) == (5, 0, 5)
    assert (m["missing_cycles"], m["missing_cycle_ranges"], m["duplicate_cycles"]) == (1, [[3, 3]], 1)
    assert m["closed_loop_from_cycle"] == 1 and m["cycles"] == 4 and m["tracked_cycles"] == 4
    assert m["engine_replayed"] is False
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
    assert m["decisions_with_missing_inputs"] == 2
    assert m["missing_inputs"] == {"2": ["td3's candidate for cycle 2 (on record in the status)"],
                                   "4": ["engine cycle 3"]}


def complete_decision(k: int, decided_for_bar: float | None = None) -> list[tuple[str, object]]:
    """Engine cycle k - 1, the request for k (5 + k / 2 bar), both candidates for k, and the decision for k, made for
    that request (or ``decided_for_bar``): nothing missing."""
    request = 5.0 + k / 2
    return [(ENGINE_CYCLE_TOPIC, engine_cycle(k - 1, 6.0, 500.0, 0.3, NAN)),
            (REFERENCE_TOPIC, LoadReference(header=header(), cycle=k, origin=0, imep_ref_bar=request)),
            (CANDIDATE_TOPIC, candidate(k, "ppo", 1_000_000 * k, 300, 40.0)),
            (CANDIDATE_TOPIC, candidate(k, "td3", 1_000_000 * k, 400, 50.0)),
            (ACTUATION_TOPIC, actuation(k, Actuation.SOURCE_AGENT, "ppo", 0)),
            (SELECTOR_STATUS_TOPIC, status(k, "ppo", 0, 500.0, reference_bar=decided_for_bar or request))]


@pytest.mark.parametrize("drop, flagged", [
    (None, {}),
    ((CANDIDATE_TOPIC, 3, "td3"), {"3": ["td3's candidate for cycle 3"]}),
    ((CANDIDATE_TOPIC, 3, "ppo"), {"3": ["ppo's candidate for cycle 3 (on record in the status)"]}),
    ((REFERENCE_TOPIC, 3, None), {"3": ["the load request for cycle 3 (6.5 bar)"]}),
    ((ENGINE_CYCLE_TOPIC, 2, None), {"3": ["engine cycle 2"]}),
])
def test_the_report_flags_each_decision_whose_inputs_the_bag_lacks(drop, flagged, tmp_path, capsys):
    """Decisions 1..5 with all their inputs, but for the one message ``drop`` (topic, cycle, agent) left out."""
    def dropped(topic: str, message) -> bool:
        return drop is not None and (topic, message.cycle, getattr(message, "agent", None)) == drop
    messages = [(t, m) for k in range(1, 6) for t, m in complete_decision(k) if not dropped(t, m)]
    write_bag(tmp_path / "run" / "bag", messages)
    assert cli.main(["report", str(tmp_path / "run")]) == (1 if flagged else 0)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["missing_inputs"] == flagged and metrics["decisions_with_missing_inputs"] == len(flagged)
    said = capsys.readouterr().out
    assert ("decisions whose inputs are missing from the bag: 1 (first: cycle 3" in said) == bool(flagged)


@pytest.mark.parametrize("source, replayed", [(EngineCycle.SOURCE_REPLAY, True), (EngineCycle.SOURCE_IMPORT, True),
                                              (EngineCycle.SOURCE_MABX, False)])
def test_a_run_on_replayed_engine_cycles_is_reported_as_open_loop(source, replayed, tmp_path, capsys):
    """The graph's commands act on a plant or an engine, never on cycles played back from a recording."""
    messages = [(t, m) for k in range(1, 6) for t, m in complete_decision(k)]
    for _, message in messages:
        if isinstance(message, EngineCycle):
            message.source = source
    write_bag(tmp_path / "run" / "bag", messages)
    assert cli.main(["report", str(tmp_path / "run")]) == 0
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["engine_replayed"] is replayed
    said = capsys.readouterr().out
    assert ("open loop: replayed engine cycles, on which the commands from cycle 1 did not act" in said) == replayed
    assert ("closed loop from cycle 1" in said) != replayed


def test_an_output_not_measured_in_a_cycle_is_left_out_of_its_figures(tmp_path):
    """A replayed log with sensor dropouts: NOx not measured in cycle 2, IMEP not in cycle 3; the report is written
    (no NaN in metrics.json) and its figures cover what was measured."""
    messages = [(t, m) for k in range(1, 7) for t, m in complete_decision(k)]
    for _, message in messages:
        if isinstance(message, EngineCycle) and message.cycle in (2, 3):
            setattr(message, "nox_ppm" if message.cycle == 2 else "imep_bar", NAN)
    write_bag(tmp_path / "run" / "bag", messages)
    assert cli.main(["report", str(tmp_path / "run")]) == 0
    text = (tmp_path / "run" / "metrics.json").read_text()
    assert "NaN" not in text   # json.loads would take it
    m = json.loads(text)
    # cycles 1 to 5 requested 5.5 to 7.5 bar; IMEP 6.0 bar measured in all but cycle 3
    assert m["tracked_cycles"] == 4
    assert m["imep_rmse_bar"] == pytest.approx(math.sqrt((0.5 ** 2 + 0.0 + 1.0 ** 2 + 1.5 ** 2) / 4))
    assert m["limits"]["nox"]["mean"] == 500.0 and m["limits"]["imep"]["max"] == 6.0


def test_a_decision_that_repeats_the_last_request_lacks_nothing(tmp_path):
    """No request for cycle 3 reached the selector either: it repeated the one for cycle 2, which the bag holds."""
    messages = [(t, m) for k in range(1, 6) for t, m in complete_decision(k, 6.0 if k == 3 else None)
                if not (t == REFERENCE_TOPIC and m.cycle == 3)]
    write_bag(tmp_path / "run" / "bag", messages)
    assert report_run(tmp_path / "run")["decisions_with_missing_inputs"] == 0


@pytest.mark.parametrize("drop, missing", [
    (lambda t, m: False, {}),
    # stopped at once (Ctrl-C): the last engine cycles unanswered, the last decision without its status
    (lambda t, m: (t != ENGINE_CYCLE_TOPIC and m.cycle > 7) or (t == SELECTOR_STATUS_TOPIC and m.cycle == 7), {}),
    # a report the MABX sent never arrived, so nothing answers it: no gap of the bag
    (lambda t, m: (t == ENGINE_CYCLE_TOPIC and m.cycle == 4) or (t != ENGINE_CYCLE_TOPIC and m.cycle == 5), {}),
    # the recorder never heard the selector (the bag declares its topics, holds none of them)
    (lambda t, m: t in (ACTUATION_TOPIC, SELECTOR_STATUS_TOPIC), {ACTUATION_TOPIC: [[1, 7]],
                                                                  SELECTOR_STATUS_TOPIC: [[1, 7]]}),
    # it heard the agents only from cycle 2 on: nothing of the candidates topic before
    (lambda t, m: t == CANDIDATE_TOPIC, {CANDIDATE_TOPIC: [[1, 7]]}),
    # it missed the first two engine cycles, which the decisions for cycles 1 and 2 answer, and an actuation
    (lambda t, m: (t == ENGINE_CYCLE_TOPIC and m.cycle < 2) or (t == ACTUATION_TOPIC and m.cycle == 5),
     {ENGINE_CYCLE_TOPIC: [[0, 1]], ACTUATION_TOPIC: [[5, 5]]}),
])
def test_the_report_fails_on_a_bag_that_misses_cycles_of_a_topic_naming_them(drop, missing, tmp_path, capsys):
    """Engine cycles 0..7 with every answer for 1..8, but for the messages ``drop`` leaves out."""
    messages = [(t, m) for k in range(1, 9) for t, m in complete_decision(k) if not drop(t, m)]
    write_bag(tmp_path / "run" / "bag", messages)
    status = cli.main(["report", str(tmp_path / "run")])
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["missing_by_topic"] == missing
    assert status == (1 if missing or metrics["decisions_with_missing_inputs"] else 0)
    said = capsys.readouterr()
    for topic, ((first, last), *_) in missing.items():
        assert f"{topic}: cycles {first if first == last else f'{first}..{last}'}" in said.err and topic in said.out
    assert ("the bag misses cycles of topics it holds" in said.err) == bool(missing)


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

    assert cli.main(["report", str(tmp_path / "killed")]) == 1   # 1: decision 2 lacks td3's candidate, as before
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
