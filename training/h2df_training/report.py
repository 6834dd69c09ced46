"""The report of a run: its bag as ``metrics.json`` and plots (``h2df report RUN_DIR``).

Any run directory with a ``bag/`` is reported: a node-graph run (the
recorder's bag, every topic), a validation run (``h2df agent validate``:
reference, engine cycles and actuation only) or a data collection. Per engine
cycle k the report joins

- ``EngineCycle`` k: the outputs measured in k, the actuation applied in it,
  the plant's status (``STATUS_FALLBACK_APPLIED``) and the hydrogen share;
- ``LoadReference`` k: the load request for k (tracking error = IMEP(k) - request(k));
- ``Actuation`` k and, where the selector ran, ``SelectorStatus`` k: the
  source of the command for k (the status's ``chosen``, else the actuation's
  agent, ``fallback`` or ``hold``), its shield flags and interventions;

and, for the latencies, every ``PolicyAction`` (agent turnaround =
``header.stamp - received_stamp``, and ``compute_time_us``) and every
``SelectorStatus`` (``turnaround_us``, the selector's own from its last awaited
input to the Actuation, and ``loop_latency_us``, engine cycle received to the
Actuation): median, p99, p99.9 and max, or ``null`` where the bag has none (a
validation run).

The closed loop starts at the first cycle an ``Actuation`` was published for:
the cycles before it are the plant's start (cycle 0 of a validation run), not
control. Where every engine cycle is a recorded one (``plant_node mode:=replay``,
an imported test file), the commands did not act on it: ``engine_replayed`` is
true and the summary says open loop. Tracking, limits, emissions, fuel
(:func:`h2df_training.metrics.closed_loop_metrics`, the same as validation's)
and the shares of sources cover the cycles from there on; a bag without any
``Actuation`` is reported whole. Missing cycles are the gaps in the
EngineCycle counters over the whole bag.

Every decision is checked against the bag (:func:`missing_inputs`): the engine cycle it answers, the load
request it decided for and each candidate that reached the selector in time must be in the bag, so that the
decision can be reproduced from it; ``decisions_with_missing_inputs`` counts those that lack one (listed in
``missing_inputs``), and ``h2df report`` exits with status 1 when there are any.

Every topic is checked for the cycles that other messages in the bag prove the graph had (:func:`missing_cycles`),
so that a cycle the recorder did not hear is told from one the graph never made (a report lost on UDP, a decision
dropped under load): engine cycle k when an actuation, a decision or a candidate answers it; the actuation and
the selector's decision for each cycle the other one holds (the selector publishes both for every decision), up
to the topic's last one (a graph stopped at once, by Ctrl-C, may leave the last one unpaired); and the cycle k+1
of every engine cycle k when a topic the bag declares (the request, the actuation, the decision, the candidates)
holds nothing at all. Which requests and candidates each decision used is :func:`missing_inputs`' check.
``missing_by_topic`` lists what lacks (ranges of cycles per topic), and ``h2df report`` exits with status 1 when
anything does, naming the topic and the cycles.

Written into the run directory: ``metrics.json``, ``report.png`` (reference
and IMEP, the four actuations with their bounds, NOx, soot and MPRR with
their limits, the active source) and ``latency.png`` where there are
latencies. A ``metrics.json`` that another command wrote (validation's) is
never replaced: the report's metrics then go to ``json_path`` only.
"""

from __future__ import annotations

import bisect
import json
import math
import pathlib
from collections import defaultdict
from dataclasses import dataclass

import matplotlib
import numpy as np
from h2df_common import signals
from h2df_common.bag import bag_message_counts, read_messages, recover_bag
from h2df_common.msgtypes import message_class
from h2df_common.stamps import ns_from_stamp
from h2df_common.topics import (ACTUATION_TOPIC, BAG_DIR, CANDIDATE_TOPIC, ENGINE_CYCLE_TOPIC, MESSAGE_TYPES,
                               REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC)
from tqdm import tqdm

from h2df_training.metrics import closed_loop_metrics, percentile_summary

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)

EngineCycle = message_class(MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
Actuation = message_class(MESSAGE_TYPES[ACTUATION_TOPIC])

WRITTEN_BY = "h2df report"
"""The ``written_by`` of the report's ``metrics.json`` (a ``metrics.json`` without it is another command's)."""
SOURCE_NAMES = {Actuation.SOURCE_FALLBACK: "fallback", Actuation.SOURCE_HOLD: "hold"}
"""``Actuation.source`` -> the name of a source that is not an agent."""
RECORDED_SOURCES = frozenset({EngineCycle.SOURCE_REPLAY, EngineCycle.SOURCE_IMPORT})
"""``EngineCycle.source`` of cycles played back from a recording, on which no command acts."""
MAX_LISTED_GAPS = 20
"""Gaps in the cycle counters listed one by one in the metrics (all are counted)."""
MAX_LISTED_DECISIONS = 20
"""Decisions with missing inputs listed one by one in the metrics (all are counted)."""


@dataclass
class RunRecord:
    """A run's bag joined per engine cycle: arrays over the N engine cycles received, in cycle order."""

    cycle: np.ndarray
    """(N,) the cycle counters."""
    outputs: np.ndarray
    """(N, 4) the outputs measured [IMEP bar, NOx ppm, soot mg/m^3, MPRR bar/deg]."""
    applied: np.ndarray
    """(N, 4) the actuation applied, message units."""
    status_flags: np.ndarray
    """(N,) ``EngineCycle.STATUS_*`` bits."""
    h2_energy_share_pct: np.ndarray
    """(N,) the hydrogen energy share [%] (NaN where the plant does not give it)."""
    reference: np.ndarray
    """(N,) the load request of each cycle [bar] (NaN where none was recorded)."""
    source: np.ndarray
    """(N,) the source of the command for each cycle (an agent's name, "fallback", "hold"; "" where none)."""
    shield_flags: np.ndarray
    """(N,) ``Actuation.SHIELD_*`` bits of the command for each cycle (0 where none)."""
    interventions: np.ndarray | None
    """(N,) the selector's shield interventions per cycle, ``None`` when the bag has no selector status."""
    duplicate_cycles: int
    """EngineCycle messages that repeated a counter already seen (the first one is kept)."""
    replayed: bool
    """Every engine cycle came from a recording (``EngineCycle.SOURCE_REPLAY`` or ``SOURCE_IMPORT``): the commands
    did not act on it."""
    agent_turnaround_us: dict[str, np.ndarray]
    """Agent -> turnaround of each of its candidates [us] (engine cycle received to candidate published)."""
    agent_compute_us: dict[str, np.ndarray]
    """Agent -> ``compute_time_us`` of each of its candidates."""
    selector_turnaround_us: np.ndarray
    """``SelectorStatus.turnaround_us`` of every decision (last awaited input received to Actuation published)."""
    loop_latency_us: np.ndarray
    """``SelectorStatus.loop_latency_us`` of every decision (engine cycle received to Actuation published)."""
    missing_inputs: dict[int, list[str]]
    """Decided cycle -> what its decision acted on that the bag lacks (:func:`missing_inputs`)."""
    answer_cycles: dict[str, np.ndarray]
    """Each cycle topic the bag declares besides the engine cycles (the request, the actuation, the decision, the
    candidates of any agent) -> the distinct cycles it holds, sorted."""

    @property
    def loop_start(self) -> int:
        """Index of the first cycle with a command: where the closed loop starts (0 when no cycle has one)."""
        commanded = np.flatnonzero(self.source != "")
        return int(commanded[0]) if commanded.size else 0


def read_run(bag: pathlib.Path) -> RunRecord:
    """Read the bag at ``bag`` and join its messages per engine cycle; ``ValueError`` if it has no EngineCycle."""
    topics = (ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, ACTUATION_TOPIC, SELECTOR_STATUS_TOPIC, CANDIDATE_TOPIC)
    counts = bag_message_counts(bag, topics)
    engine, reference, actuation, status = {}, {}, {}, {}
    candidates: set[tuple[str, int]] = set()
    duplicates = 0
    turnaround, compute = defaultdict(list), defaultdict(list)
    for topic, _, m in tqdm(read_messages(bag, topics), desc="reading the bag", unit="msg",
                            total=sum(counts.values()), leave=False, disable=None):   # tty only
        if topic == ENGINE_CYCLE_TOPIC:
            duplicates += m.cycle in engine
            engine.setdefault(m.cycle, m)
        elif topic == REFERENCE_TOPIC:
            reference[m.cycle] = m.imep_ref_bar
        elif topic == ACTUATION_TOPIC:
            actuation[m.cycle] = m
        elif topic == SELECTOR_STATUS_TOPIC:
            status[m.cycle] = m
        else:
            candidates.add((m.agent, m.cycle))
            turnaround[m.agent].append((ns_from_stamp(m.header.stamp) - ns_from_stamp(m.received_stamp)) / 1e3)
            compute[m.agent].append(m.compute_time_us)
    if not engine:
        raise ValueError(f"{bag} holds no {MESSAGE_TYPES[ENGINE_CYCLE_TOPIC]} messages on {ENGINE_CYCLE_TOPIC}: "
                         "nothing to report")

    cycles = sorted(engine)
    messages = [engine[k] for k in cycles]
    held = {topic: set(by_cycle) for topic, by_cycle in (
        (REFERENCE_TOPIC, reference), (ACTUATION_TOPIC, actuation), (SELECTOR_STATUS_TOPIC, status),
        (CANDIDATE_TOPIC, {cycle for _, cycle in candidates})) if topic in counts}

    def source(k: int) -> str:
        if k in status:
            return status[k].chosen
        if k in actuation:
            a = actuation[k]
            return a.agent if a.source == Actuation.SOURCE_AGENT else SOURCE_NAMES.get(a.source, f"source {a.source}")
        return ""

    return RunRecord(
        cycle=np.array(cycles),
        outputs=np.array([[getattr(m, f) for f in signals.OUTPUT_FIELDS] for m in messages]),
        applied=np.array([[getattr(m, f) for f in signals.ACTUATOR_FIELDS] for m in messages]),
        status_flags=np.array([m.status_flags for m in messages], np.uint32),
        h2_energy_share_pct=np.array([m.h2_energy_share_pct for m in messages]),
        reference=np.array([reference.get(k, np.nan) for k in cycles]),
        source=np.array([source(k) for k in cycles]),
        shield_flags=np.array([actuation[k].shield_flags if k in actuation else 0 for k in cycles], np.uint32),
        interventions=np.array([status[k].interventions if k in status else 0 for k in cycles]) if status else None,
        duplicate_cycles=duplicates,
        replayed=all(m.source in RECORDED_SOURCES for m in messages),
        agent_turnaround_us={a: np.array(v) for a, v in sorted(turnaround.items())},
        agent_compute_us={a: np.array(v) for a, v in sorted(compute.items())},
        selector_turnaround_us=np.array([s.turnaround_us for s in status.values()]),
        loop_latency_us=np.array([s.loop_latency_us for s in status.values()]),
        missing_inputs=missing_inputs(status, set(engine), reference, candidates),
        answer_cycles={topic: np.array(sorted(in_bag), dtype=np.int64) for topic, in_bag in held.items()})


def missing_cycles(run: RunRecord) -> dict[str, list[tuple[int, int]]]:
    """Topic -> the runs of cycles (first, last) the bag lacks of it although other messages of the bag prove the
    graph had them (see the module docstring); empty when nothing lacks."""
    held = run.answer_cycles
    answered = [held[topic] - 1 for topic in (ACTUATION_TOPIC, SELECTOR_STATUS_TOPIC, CANDIDATE_TOPIC) if topic in held]
    expected = {ENGINE_CYCLE_TOPIC: (np.unique(np.concatenate([np.empty(0, np.int64), *answered])), run.cycle)}
    for topic, partner in ((ACTUATION_TOPIC, SELECTOR_STATUS_TOPIC), (SELECTOR_STATUS_TOPIC, ACTUATION_TOPIC)):
        if topic in held and partner in held:
            expected[topic] = (_up_to(held[partner], held[topic]), held[topic])
    for topic, cycles in held.items():
        if not cycles.size:
            expected[topic] = (run.cycle[:-1] + 1, cycles)
    missing = {topic: np.setdiff1d(wanted, cycles) for topic, (wanted, cycles) in expected.items()}
    return {topic: _runs(lacking) for topic, lacking in missing.items() if lacking.size}


def _up_to(wanted: np.ndarray, held: np.ndarray) -> np.ndarray:
    """``wanted`` up to the last of the non-empty ``held``."""
    return wanted[wanted <= held[-1]] if held.size else wanted[:0]


def _runs(cycles: np.ndarray) -> list[tuple[int, int]]:
    """Sorted distinct ``cycles`` as runs of consecutive ones, (first, last) each."""
    breaks = np.flatnonzero(np.diff(cycles) > 1)
    starts, ends = np.r_[cycles[:1], cycles[breaks + 1]], np.r_[cycles[breaks], cycles[-1:]]
    return [(int(a), int(b)) for a, b in zip(starts, ends)]


def describe_missing(missing: dict[str, list]) -> str:
    """:func:`missing_cycles` (or its ``missing_by_topic`` in the metrics) in words, one topic after the other."""
    def cycles(runs) -> str:
        listed = ", ".join(str(a) if a == b else f"{a}..{b}" for a, b in runs[:MAX_LISTED_GAPS])
        return listed + (", ..." if len(runs) > MAX_LISTED_GAPS else "")
    return "; ".join(f"{topic}: cycles {cycles(runs)}" for topic, runs in missing.items())


def missing_inputs(statuses: dict[int, object], engine_cycles: set[int], references: dict[int, float],
                   candidates: set[tuple[str, int]]) -> dict[int, list[str]]:
    """Decided cycle -> what its decision acted on that the bag lacks, in words; decisions lacking nothing left out.

    ``statuses`` maps each decided cycle k+1 to its ``SelectorStatus``; the bag holds the engine cycles
    ``engine_cycles``, the requests ``references`` (cycle -> bar) and the candidates ``candidates`` ((agent,
    cycle)). A decision acted on the engine cycle it answers, the request its ``reference_imep_bar`` names (the
    LoadReference for k+1, or, when none came, the latest one before it with that value, which the selector
    repeats), and the candidate for k+1 of each agent ``offered`` marks. A chosen candidate that the status holds on
    record is still missing from the bag, and said so.
    """
    request_cycles = sorted(references)
    missing: dict[int, list[str]] = {}
    for cycle, status in sorted(statuses.items()):
        lacks = [] if status.answers_cycle in engine_cycles else [f"engine cycle {status.answers_cycle}"]
        request = status.reference_imep_bar
        if math.isfinite(request) and cycle not in references:
            before = bisect.bisect_left(request_cycles, cycle)
            if before == 0 or references[request_cycles[before - 1]] != request:
                lacks.append(f"the load request for cycle {cycle} ({request:.4g} bar)")
        for agent, offered in zip(status.candidates, status.offered):
            if offered and (agent, cycle) not in candidates:
                kept = " (on record in the status)" if agent == status.chosen else ""
                lacks.append(f"{agent}'s candidate for cycle {cycle}{kept}")
        if lacks:
            missing[cycle] = lacks
    return missing


def cycle_gaps(cycles: np.ndarray) -> list[tuple[int, int]]:
    """The runs of missing counters in sorted, distinct ``cycles``, as (first missing, last missing)."""
    return _runs(np.setdiff1d(np.arange(cycles[0], cycles[-1] + 1), cycles))


def latency_summary(values) -> dict | None:
    """Median, p99, p99.9 and largest of latencies ``values`` (``None`` when there are none)."""
    summary = percentile_summary(values)
    if summary is None:
        return None
    return {"median": summary["median"], "p99": summary["p99"], "p99.9": float(np.percentile(values, 99.9)),
            "max": summary["max"]}


def run_metrics(run: RunRecord) -> dict:
    """The report's metrics of ``run`` (see the module docstring), JSON without NaN."""
    gaps = cycle_gaps(run.cycle)
    loop = slice(run.loop_start, None)
    metrics = {
        "engine_cycles": len(run.cycle), "first_cycle": int(run.cycle[0]), "last_cycle": int(run.cycle[-1]),
        "missing_cycles": sum(last - first + 1 for first, last in gaps),
        "missing_cycle_ranges": [list(gap) for gap in gaps[:MAX_LISTED_GAPS]],
        "duplicate_cycles": run.duplicate_cycles,
        "closed_loop_from_cycle": int(run.cycle[run.loop_start]),
        "engine_replayed": run.replayed,
        **closed_loop_metrics(run.reference[loop], run.outputs[loop], run.applied[loop], run.shield_flags[loop],
                              run.h2_energy_share_pct[loop]),
    }
    metrics["shield"]["interventions"] = None if run.interventions is None else int(run.interventions[loop].sum())
    names, counts = np.unique(run.source[loop], return_counts=True)
    metrics["sources"] = {str(name or "none"): {"cycles": int(n), "share": float(n / counts.sum())}
                          for name, n in zip(names, counts)}
    metrics["plant_fallback_cycles"] = int(np.count_nonzero(run.status_flags[loop]
                                                            & EngineCycle.STATUS_FALLBACK_APPLIED))
    agents = {agent: {"candidates": len(run.agent_turnaround_us[agent]),
                      "turnaround_us": latency_summary(run.agent_turnaround_us[agent]),
                      "compute_time_us": latency_summary(run.agent_compute_us[agent])}
              for agent in run.agent_turnaround_us}
    metrics["missing_by_topic"] = {topic: [list(r) for r in runs[:MAX_LISTED_GAPS]]
                                   for topic, runs in missing_cycles(run).items()}
    metrics["decisions_with_missing_inputs"] = len(run.missing_inputs)
    metrics["missing_inputs"] = {str(cycle): lacks for cycle, lacks in
                                 list(run.missing_inputs.items())[:MAX_LISTED_DECISIONS]}
    metrics["latency"] = {"agents": agents or None,
                          "selector_turnaround_us": latency_summary(run.selector_turnaround_us),
                          "loop_latency_us": latency_summary(run.loop_latency_us)}
    return metrics


def plot_run(path: pathlib.Path, run: RunRecord, title: str) -> None:
    """``report.png``: reference and IMEP, the four actuations with bounds, NOx, soot and MPRR with limits, sources."""
    time_s = run.cycle * signals.CYCLE_TIME_S
    limited = ("nox", "soot", "mprr")
    panels = 1 + len(signals.ACTUATORS) + len(limited) + 1
    figure, axes = plt.subplots(panels, 1, figsize=(12, 1.8 * panels), sharex=True)
    axes[0].plot(time_s, run.outputs[:, 0], color="tab:blue", lw=0.8, label="IMEP")
    axes[0].plot(time_s, run.reference, color="k", lw=1.0, ls="--", label="reference", zorder=3)   # on top
    axes[0].set_ylabel(f"IMEP [{signals.output('imep').unit}]")
    axes[0].legend(loc="upper right", ncol=2)
    for ax, i, a in zip(axes[1:], range(len(signals.ACTUATORS)), signals.ACTUATORS):
        ax.plot(time_s, run.applied[:, i], color="tab:green", lw=0.8)
        for bound in (a.lower, a.upper):
            ax.axhline(bound, color="0.6", lw=0.6, ls=":")
        ax.set_ylabel(f"{a.name} [{a.unit}]")
    for ax, name in zip(axes[1 + len(signals.ACTUATORS):], limited):
        o = signals.output(name)
        ax.plot(time_s, run.outputs[:, signals.OUTPUT_NAMES.index(name)], color="tab:purple", lw=0.8)
        ax.axhline(o.hard_limit, color="tab:red", lw=1.0, label="hard limit")
        ax.axhline(o.soft_limit, color="tab:orange", lw=1.0, ls="--", label="soft limit")
        ax.set_ylabel(f"{name} [{o.unit}]")
        ax.legend(loc="upper right", ncol=2)
    commanded = run.source != ""
    names = sorted(set(run.source[commanded]))
    for row, name in enumerate(names):
        axes[-1].plot(time_s[run.source == name], np.full(np.count_nonzero(run.source == name), row), "|", ms=6)
    axes[-1].set_yticks(range(len(names)), names)
    axes[-1].set_ylim(-0.5, max(len(names), 1) - 0.5)
    axes[-1].set_ylabel("source")
    axes[-1].set_xlabel("engine time [s] (cycle x 0.08 s)")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_latency(path: pathlib.Path, run: RunRecord) -> None:
    """``latency.png``: histograms of each agent's turnaround, the selector's and the loop latency."""
    series = {f"agent {a}": v for a, v in run.agent_turnaround_us.items()}
    if run.selector_turnaround_us.size:
        series["selector"] = run.selector_turnaround_us
        series["loop (engine cycle to actuation)"] = run.loop_latency_us
    figure, ax = plt.subplots(figsize=(8, 4))
    every = np.concatenate(list(series.values()))
    bins = np.geomspace(max(every.min(), 1.0), max(every.max(), 2.0), 60)
    for name, values in series.items():
        ax.hist(np.clip(values, bins[0], bins[-1]), bins=bins, histtype="step", lw=1.2,
                label=f"{name}: p99 {np.percentile(values, 99):.0f} us")
    ax.set_xscale("log")
    ax.set_xlabel("latency [us]")
    ax.set_ylabel("cycles")
    ax.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def report_run(run_dir: pathlib.Path, json_path: pathlib.Path | None = None) -> dict:
    """Report the run at ``run_dir``: write ``metrics.json`` and the plots there (and the metrics to ``json_path``).

    A bag whose recorder was killed inside a flush is first recovered
    (:func:`h2df_common.bag.recover_bag`). Raises ``FileNotFoundError`` when
    ``run_dir`` has no bag, ``ValueError`` when the bag has no engine cycles
    or ``run_dir/metrics.json`` is another command's and no ``json_path`` was
    given. Returns the metrics.
    """
    run_dir = pathlib.Path(run_dir)
    bag = run_dir / BAG_DIR
    if not (bag / "metadata.yaml").is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory: no rosbag2 bag in {bag} (a run directory "
                                "holds bag/ from the recorder, `h2df rig run` or `h2df agent validate`)")
    targets = metrics_targets(run_dir, json_path)
    recovered_bytes = recover_bag(bag)
    run = read_run(bag)
    metrics = {"written_by": WRITTEN_BY, "run_dir": str(run_dir), "recovered_bytes": recovered_bytes,
               **run_metrics(run)}
    for target in targets:
        target.write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    rmse = metrics["imep_rmse_bar"]
    plot_run(run_dir / "report.png", run,
             f"{run_dir.name}: IMEP RMSE {'n/a' if rmse is None else f'{rmse:.3f} bar'}, "
             f"{metrics['cycles_above_any_hard_limit']} cycles above a hard limit, "
             f"{metrics['missing_cycles']} cycles missing")
    if run.agent_turnaround_us or run.selector_turnaround_us.size:
        plot_latency(run_dir / "latency.png", run)
    return metrics


def metrics_targets(run_dir: pathlib.Path, json_path: pathlib.Path | None = None) -> list[pathlib.Path]:
    """Where :func:`report_run` writes the metrics: ``run_dir/metrics.json`` unless another command's lies there,
    and ``json_path``; ``ValueError`` when that leaves nowhere."""
    metrics_file = pathlib.Path(run_dir) / "metrics.json"
    foreign = metrics_file.is_file() and json.loads(metrics_file.read_text()).get("written_by") != WRITTEN_BY
    if foreign and json_path is None:
        raise ValueError(f"{metrics_file} was written by another command and is kept; pass --json PATH to write "
                         "the report's metrics elsewhere")
    return ([] if foreign else [metrics_file]) + ([pathlib.Path(json_path)] if json_path is not None else [])


def format_summary(metrics: dict) -> str:
    """A few lines for the terminal: cycles, tracking, limits, sources and latency p99s of the report's metrics."""
    rmse = metrics["imep_rmse_bar"]
    first = metrics["closed_loop_from_cycle"]
    loop = (f"open loop: replayed engine cycles, on which the commands from cycle {first} did not act"
            if metrics["engine_replayed"] else f"closed loop from cycle {first}")
    lines = [f"cycles {metrics['engine_cycles']} ({metrics['first_cycle']}..{metrics['last_cycle']}), "
             f"missing {metrics['missing_cycles']}, {loop}",
             f"IMEP RMSE {'n/a' if rmse is None else f'{rmse:.3f} bar'}, cycles above a hard limit "
             f"{metrics['cycles_above_any_hard_limit']}, above a soft limit {metrics['cycles_above_any_soft_limit']}, "
             f"plant fallback cycles {metrics['plant_fallback_cycles']}",
             "sources: " + ", ".join(f"{name} {s['share']:.1%}" for name, s in metrics["sources"].items())]
    if metrics["missing_by_topic"]:
        lines.append(f"the bag misses cycles: {describe_missing(metrics['missing_by_topic'])}")
    if metrics["decisions_with_missing_inputs"]:
        first, lacks = next(iter(metrics["missing_inputs"].items()))
        lines.append(f"decisions whose inputs are missing from the bag: {metrics['decisions_with_missing_inputs']} "
                     f"(first: cycle {first}, {'; '.join(lacks)}; all listed in metrics.json)")
    if rmse is not None:
        steady, transient = metrics["imep_rmse_steady_bar"], metrics["imep_rmse_transient_bar"]
        h2 = metrics["actuator_travel"]["doi_h2"]
        lines.append(f"IMEP RMSE in steady state {'n/a' if steady is None else f'{steady:.3f} bar'}, in transients "
                     f"{'n/a' if transient is None else f'{transient:.3f} bar'}; DOI H2 moved "
                     f"{h2['mean_abs_change_per_cycle']:.4f} ms per cycle ({h2['share_of_rate_limit']:.0%} of its "
                     "rate limit)")
    latency = metrics["latency"]
    for agent, figures in (latency["agents"] or {}).items():
        lines.append(f"agent {agent}: turnaround p99 {figures['turnaround_us']['p99']:.0f} us, "
                     f"compute p99 {figures['compute_time_us']['p99']:.0f} us")
    if latency["selector_turnaround_us"] is not None:
        lines.append(f"selector: turnaround p99 {latency['selector_turnaround_us']['p99']:.0f} us, "
                     f"loop latency p99 {latency['loop_latency_us']['p99']:.0f} us")
    return "\n".join(lines)
