"""The fault matrix: the whole graph on the virtual rig, every node a real process, faults injected.

Four runs through the MABX bridge and the virtual MABX (``h2df_bringup.rig``),
each shared by the faults it injects one after the other (module-scoped
fixtures), so that each fault has the graph to itself and a recovery after it:

- ``network`` (lockstep): 20 % of the cycle reports lost, then the MABX silent;
- ``datagrams`` (lockstep): reports duplicated, reordered and corrupted, then
  the bridge killed (SIGKILL) and restarted;
- ``agents`` (lockstep): PPO's policy emitting NaN; TD3 killed (SIGKILL), which
  leaves no valid agent, and restarted; PPO restarted without the fault; then
  the recorder killed (SIGKILL);
- ``timing`` (real time, where timing is the point): reports delayed past the
  bridge's deadline; TD3 late every cycle; PPO's policy emitting infinity
  (now no agent is valid); PPO restarted without the fault.

The virtual MABX's faults are its parameters (``h2df_mabx_bridge.faults.FaultConfig``),
the agents' their ``fault`` parameters, both set as ``--set`` would; processes
are killed and restarted with ``RigRun.kill`` and ``RigRun.restart``. For each
fault of the table :data:`FAULTS` one test checks, from the bag (and
``/diagnostics`` in it) and ``config.json``: every actuation sent stays inside
the bounds and rate limits; the fallback takes over within one cycle where
nothing valid is there; the fault shows on ``/diagnostics``; no other node
crashed; after recovery the agents drive again. The killed recorder's bag has
a test of its own.
"""

from __future__ import annotations

import json
import pathlib
import signal
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import pytest
from h2df_agent.selector import FALLBACK
from h2df_agent.selector_node import DIAGNOSTIC_NAME as SELECTOR
from h2df_bringup.rig.plan import RigConfig, plan_graph
from h2df_bringup.rig.run import CONFIG_FILE, RigRun
from h2df_mabx_bridge.bridge_node import DIAGNOSTIC_NAME as BRIDGE
from h2df_mabx_bridge.virtual_mabx import DIAGNOSTIC_NAME as VIRTUAL_MABX
from h2df_common import signals
from h2df_common.bag import bag_message_counts, read_messages, recover_bag
from h2df_common.msgtypes import message_class
from h2df_common.stamps import ns_from_stamp
from h2df_common.topics import (ACTUATION_TOPIC, CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, MESSAGE_TYPES,
                               SELECTOR_STATUS_TOPIC)

pytestmark = pytest.mark.graph

EngineCycle = message_class(MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
DiagnosticStatus = message_class("diagnostic_msgs/msg/DiagnosticStatus")
LEVELS = {"WARN": DiagnosticStatus.WARN, "ERROR": DiagnosticStatus.ERROR}
"""The /diagnostics levels a fault may show with (the rosbags constants, ints like the levels it reads)."""
AGENTS = ("ppo", "td3")

LOCKSTEP_DEADLINE_S = 0.2
"""The virtual MABX's lockstep deadline here (default 0.5 s): a cycle without a command waits this long."""
UNTIL_STOPPED = 4000
"""The cycles of a run that the test ends itself, once its faults have passed (more than it ever needs)."""
AFTER_RECOVERY = 50
"""Cycles a run goes on after a fault's recovery before the next fault (or the end)."""
BACK_WITHIN = 1000
"""A restarted node that no decision has taken up again after this many cycles is given up for lost."""
AGENT_SHARE = 0.8
"""Once an agent drives again after recovery, agents drive at least this share of the cycles until the next fault
or the end. (How soon it drives again is a figure, not a test: after a restart DDS takes seconds to match.)"""
TOLERANCE = 1e-9
"""Rounding allowed on the rate limit (message units)."""

LOSS, LOSS_FROM, LOSS_UNTIL = 0.2, 100, 200
SILENCE_AT, SILENCE_CYCLES = 300, 8
"""The MABX silent for 8 lockstep deadlines (1.6 s): longer than the bridge's timeout (1 s)."""
NETWORK_CYCLES = 400
DATAGRAM_FAULT, DATAGRAMS_FROM, DATAGRAMS_UNTIL = 0.1, 100, 200
"""Each report in the window: duplicated, reordered or corrupted with this probability each."""
NAN_FROM = 100
DELAY_FROM, DELAY_UNTIL = 15, 45
DELAY_S = 0.06
"""A delayed report comes this late: past the bridge's deadline (0.04 s), before the next report (0.08 s)."""
DELAY_FRACTION = 0.2
LATE_FROM, LATE_S = 80, 0.1
"""TD3 answers every cycle from LATE_FROM this late: past the selector's deadline (0.04 s) and longer than a cycle,
never in time however busy the machine."""
INF_FROM = 115


def mabx_config(clock: str, cycles: int, *settings: str) -> RigConfig:
    """The graph on the virtual MABX with ``settings`` (``NODE.PARAM=VALUE``, as ``h2df rig run --set``)."""
    deadline = (f"virtual_mabx.deadline_s={LOCKSTEP_DEADLINE_S}",) if clock == "lockstep" else ()
    return RigConfig(plant="mabx", clock=clock, cycles=cycles, agents=AGENTS, overrides=(*deadline, *settings))


def window(first: int, until: int) -> tuple[str, ...]:
    """The virtual MABX's settings that keep its per-report faults to cycles ``first`` .. ``until - 1``."""
    return f"virtual_mabx.faults_from_cycle={first}", f"virtual_mabx.faults_until_cycle={until}"


@dataclass
class FaultRun:
    """A finished fault run: its directory, the cycles at which its faults began and ended, and its bag."""

    run_dir: pathlib.Path
    events: dict[str, int]
    """Event name -> engine cycle: where a fault began, where it was over."""
    chosen_after_recorder_kill: Counter | None = None
    """The sources of the decisions the runner saw after the recorder was killed (they are not in the bag)."""
    unrecorded: tuple[tuple[str, str], ...] = ()
    """(event, event) windows in which the bag may lack a restarted source's cycles: the recorder takes a restarted
    node's messages only once its DDS participant has matched the new one, up to seconds after the loop did."""
    recovered_bytes: int = field(init=False)
    """What ``recover_bag`` cut off the bag, which it does first (0: nothing, the bag opens as the recorder left it)."""

    def __post_init__(self) -> None:
        self.recovered_bytes = recover_bag(self.run_dir / "bag")

    @cached_property
    def messages(self) -> dict[str, list]:
        """Topic -> its messages, in the order the recorder received them."""
        by_topic: dict[str, list] = {topic: [] for topic in MESSAGE_TYPES}
        for topic, _, message in read_messages(self.run_dir / "bag", MESSAGE_TYPES):
            by_topic[topic].append(message)
        return by_topic

    @cached_property
    def engine(self) -> dict[int, object]:
        """Engine cycle number -> its EngineCycle (the first, should one come twice)."""
        cycles: dict[int, object] = {}
        for message in self.messages[ENGINE_CYCLE_TOPIC]:
            cycles.setdefault(message.cycle, message)
        return cycles

    @cached_property
    def statuses(self) -> dict[int, object]:
        """Decided cycle -> its SelectorStatus."""
        return {status.cycle: status for status in self.messages[SELECTOR_STATUS_TOPIC]}

    @cached_property
    def end(self) -> int:
        """The last engine cycle whose answer is in the bag (a run stopped mid-cycle has a later, unanswered one)."""
        return max(status.answers_cycle for status in self.statuses.values())

    @cached_property
    def config(self) -> dict:
        """The run's config.json."""
        return json.loads((self.run_dir / CONFIG_FILE).read_text())

    def event(self, name: str) -> int:
        """The engine cycle of event ``name``; "end": the one after the last answered cycle."""
        return self.end + 1 if name == "end" else self.events[name]


def actuation(message) -> np.ndarray:
    """The four actuator values of an Actuation or an EngineCycle (applied), message units."""
    return np.array([getattr(message, f) for f in signals.ACTUATOR_FIELDS])


# The properties, one helper each.

def unsafe_actuations(run: FaultRun) -> list[str]:
    """Every Actuation sent that is not finite, lies outside the actuator bounds, or moves an actuator by more than its
    rate limit from the actuation applied in the engine cycle it answers: one line each, saying which and why. The
    engine cycle must be in the bag, but in the run's ``unrecorded`` windows (there: finite and bounds only)."""
    problems = []
    unrecorded = {k for first, until in run.unrecorded for k in range(run.event(first), run.event(until))}
    for message in run.messages[ACTUATION_TOPIC]:
        u = actuation(message)
        answered = run.engine.get(message.answers_cycle)
        if not np.isfinite(u).all():
            problems.append(f"cycle {message.cycle}: not finite {u}")
        elif np.any(u < signals.ACTUATOR_LOWER) or np.any(u > signals.ACTUATOR_UPPER):
            problems.append(f"cycle {message.cycle}: {u} outside the bounds")
        elif answered is None:
            if message.answers_cycle not in unrecorded:
                problems.append(f"cycle {message.cycle}: answers engine cycle {message.answers_cycle}, not in the bag")
        elif np.any(np.abs(u - actuation(answered)) > signals.ACTUATOR_MAX_STEP + TOLERANCE):
            problems.append(f"cycle {message.cycle}: {u} moves by {np.abs(u - actuation(answered))} from the applied "
                            f"{actuation(answered)}, above the rate limits {signals.ACTUATOR_MAX_STEP}")
    return problems


def stale_cycles_forwarded(run: FaultRun) -> list[int]:
    """Engine cycles that reached the graph not above every cycle before them (repeated, reordered or stale)."""
    order = [message.cycle for message in run.messages[ENGINE_CYCLE_TOPIC]]
    return [k for previous, k in zip(order, order[1:]) if k <= previous]


def lost_reports(run: FaultRun) -> list[int]:
    """The engine cycles missing from the bag between its first and its last: reports that never reached the graph."""
    return sorted(set(range(min(run.engine), max(run.engine) + 1)) - set(run.engine))


def commandless_cycles_not_on_base(run: FaultRun) -> list[int]:
    """Engine cycles without an Actuation for them (the report before was lost, or the selector did not answer it:
    a killed source's last report, a stalled machine) that did not run on the MABX's base calibration."""
    commanded = {message.cycle for message in run.messages[ACTUATION_TOPIC]}
    return [k for k, message in run.engine.items() if k > min(run.engine) and k not in commanded
            and not message.status_flags & EngineCycle.STATUS_FALLBACK_APPLIED]


def fallback_latency(run: FaultRun, faulty_agents: tuple[str, ...], first: int, until: int) -> int:
    """Cycles from the first faulty cycle ``first`` until a faulty agent is no longer applied before ``until``:
    0 when the decision for ``first`` already took the next candidate or the fallback and none after it took one."""
    applied = [k for k in range(first, until) if k in run.statuses and run.statuses[k].chosen in faulty_agents]
    return max(applied) - first + 1 if applied else 0


def evidence(run: FaultRun, name: str, key: str) -> int:
    """What /diagnostics in the bag shows of a fault: the highest value of counter ``key`` of the status ``name``,
    or for ``key`` WARN or ERROR how many of its statuses had at least that level."""
    statuses = [s for array in run.messages[DIAGNOSTICS_TOPIC] for s in array.status if s.name == name]
    if key in LEVELS:
        return sum(s.level >= LEVELS[key] for s in statuses)
    return max((int(pair.value) for s in statuses for pair in s.values if pair.key == key), default=0)


def crashed_nodes(run: FaultRun) -> dict[str, str]:
    """Nodes that exited early or with a status other than 0, leaving out the processes killed on purpose."""
    return {name: f"exit status {node['exit_status']}, died at cycle {node['died_at_cycle']}"
            for name, node in run.config["nodes"].items()
            if node["died_at_cycle"] is not None or (node["exit_status"] != 0 and not node["killed"])}


def driver(run: FaultRun, k: int) -> str:
    """Who drove engine cycle ``k``: the MABX's base calibration, or the source the selector chose for it."""
    if run.engine[k].status_flags & EngineCycle.STATUS_FALLBACK_APPLIED:
        return "base calibration"
    return run.statuses[k].chosen if k in run.statuses else ""


def recovery(run: FaultRun, since: int, until: int) -> tuple[int | None, float]:
    """The first engine cycle from ``since`` on that an agent drove (the selector chose it and the MABX applied
    it), and the share of the cycles from there to ``until`` that agents drove."""
    cycles = [k for k in run.engine if since <= k < until]
    driven = [k for k in cycles if driver(run, k) in AGENTS]
    if not driven:
        return None, 0.0
    rest = [k for k in cycles if k >= driven[0]]
    return driven[0], sum(driver(run, k) in AGENTS for k in rest) / len(rest)


# The runs.

@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> pathlib.Path:
    return tmp_path_factory.mktemp("fault_matrix")


@pytest.fixture(scope="module")
def network(runs) -> FaultRun:
    """20 % of the reports lost in LOSS_FROM..LOSS_UNTIL, then the MABX silent from SILENCE_AT."""
    config = mabx_config("lockstep", NETWORK_CYCLES, f"virtual_mabx.drop_fraction={LOSS}",
                         *window(LOSS_FROM, LOSS_UNTIL), f"virtual_mabx.silence_at_cycle={SILENCE_AT}",
                         f"virtual_mabx.silence_cycles={SILENCE_CYCLES}")
    with RigRun(plan_graph(config, runs / "network")) as run:
        run.wait(progress=False)
    return FaultRun(runs / "network", {"loss": LOSS_FROM, "loss over": LOSS_UNTIL, "silence": SILENCE_AT,
                                       "silence over": SILENCE_AT + SILENCE_CYCLES})


@pytest.fixture(scope="module")
def datagrams(runs) -> FaultRun:
    """Reports duplicated, reordered and corrupted in DATAGRAMS_FROM..DATAGRAMS_UNTIL; then the bridge killed and
    restarted."""
    config = mabx_config("lockstep", UNTIL_STOPPED, *window(DATAGRAMS_FROM, DATAGRAMS_UNTIL),
                         *(f"virtual_mabx.{fault}_fraction={DATAGRAM_FAULT}" for fault in
                           ("duplicate", "reorder", "corrupt")))
    with RigRun(plan_graph(config, runs / "datagrams")) as run:
        run.wait(until_cycle=DATAGRAMS_UNTIL + AFTER_RECOVERY, progress=False)
        run.kill("mabx_bridge")   # the cycle of the kill is read from the bag below: this watch lags the loop
        run.restart("mabx_bridge")
        up = run.watch.last_cycle
        back = back_in_the_loop(run)
        run.wait(until_cycle=back + AFTER_RECOVERY, progress=False)
    fault_run = FaultRun(runs / "datagrams", {"datagrams": DATAGRAMS_FROM, "datagrams over": DATAGRAMS_UNTIL,
                                              "bridge up": up}, unrecorded=(("bridge killed", "bridge recorded"),))
    killed = max(m.cycle for m in stamped_before_kill(fault_run, "mabx_bridge", fault_run.engine.values()))
    fault_run.events["bridge killed"] = killed
    fault_run.events["bridge back"] = min(s.answers_cycle for s in fault_run.statuses.values()
                                          if s.answers_cycle > killed)   # the first of its cycles answered
    fault_run.events["bridge recorded"] = min(k for k in fault_run.engine if k > killed)
    return fault_run


@pytest.fixture(scope="module")
def agents(runs) -> FaultRun:
    """PPO's policy NaN from NAN_FROM; TD3 killed and restarted; PPO restarted without the fault; the recorder
    killed, and the run going on after it."""
    config = mabx_config("lockstep", UNTIL_STOPPED, "agent_ppo.fault=nan", f"agent_ppo.fault_start_cycle={NAN_FROM}")
    events = {"nan": NAN_FROM}
    with RigRun(plan_graph(config, runs / "agents")) as run:
        run.wait(until_cycle=NAN_FROM + AFTER_RECOVERY, progress=False)
        run.kill("agent_td3")   # the cycle of the kill is read from the bag below: this watch lags the loop
        run.wait(until_cycle=run.watch.last_cycle + AFTER_RECOVERY, progress=False)
        run.restart("agent_td3")
        events["td3 up"] = run.watch.last_cycle
        run.wait(until_cycle=back_in_the_loop(run, ("td3",)) + AFTER_RECOVERY, progress=False)
        run.kill("agent_ppo", signal.SIGTERM)   # the broken policy replaced: started again without the fault
        events["ppo replaced"] = run.watch.last_cycle
        run.restart("agent_ppo", {"fault": ""})
        events["ppo up"] = run.watch.last_cycle
        recorded_until(run, back_in_the_loop(run, ("ppo",)) + AFTER_RECOVERY)   # PPO's return is in the bag
        run.wait(until_cycle=run.watch.last_cycle + AFTER_RECOVERY, progress=False)   # and a while after a flush
        run.kill("recorder")
        events["recorder killed"] = run.watch.last_cycle
        before = Counter(run.watch.chosen)
        run.wait(until_cycle=run.watch.last_cycle + AFTER_RECOVERY, progress=False)
        after = run.watch.chosen - before
    fault_run = FaultRun(runs / "agents", events, after)
    last = max(stamped_before_kill(fault_run, "agent_td3", (c for c in fault_run.messages[CANDIDATE_TOPIC]
                                                            if c.agent == "td3")), key=lambda c: c.cycle)
    last_cycle = last_offered(fault_run, "td3", last.cycle)
    events["td3 killed"] = last.answers_cycle + last_cycle - last.cycle
    events["td3 gone"] = last_cycle + 1   # the first cycle without TD3
    events["td3 back"] = back(fault_run, "td3", events["td3 killed"])
    events["ppo back"] = back(fault_run, "ppo", events["ppo replaced"])
    return fault_run


@pytest.fixture(scope="module")
def timing(runs) -> FaultRun:
    """In real time: reports delayed DELAY_S in DELAY_FROM..DELAY_UNTIL; TD3 late by LATE_S from LATE_FROM; PPO's
    policy infinite from INF_FROM; PPO restarted without the fault."""
    config = mabx_config("realtime", UNTIL_STOPPED, f"virtual_mabx.delay_fraction={DELAY_FRACTION}",
                         f"virtual_mabx.delay_s={DELAY_S}", *window(DELAY_FROM, DELAY_UNTIL),
                         "agent_td3.fault=late", f"agent_td3.fault_delay_s={LATE_S}",
                         f"agent_td3.fault_start_cycle={LATE_FROM}",
                         "agent_ppo.fault=inf", f"agent_ppo.fault_start_cycle={INF_FROM}")
    events = {"delays": DELAY_FROM, "delays over": DELAY_UNTIL, "late": LATE_FROM, "inf": INF_FROM}
    with RigRun(plan_graph(config, runs / "timing")) as run:
        run.wait(until_cycle=INF_FROM + 20, progress=False)
        run.kill("agent_ppo", signal.SIGTERM)   # the broken policy replaced: started again without the fault
        events["ppo replaced"] = run.watch.last_cycle
        run.restart("agent_ppo", {"fault": ""})
        events["ppo up"] = run.watch.last_cycle
        run.wait(until_cycle=back_in_the_loop(run, ("ppo",)) + AFTER_RECOVERY, progress=False)
    fault_run = FaultRun(runs / "timing", events)
    events["ppo back"] = back(fault_run, "ppo", events["ppo replaced"])
    return fault_run


def stamped_before_kill(run: FaultRun, node: str, messages: Iterable) -> list:
    """Those of ``messages`` stamped before ``node`` was killed (its one kill): what its killed process published.
    The runner's watch cannot tell: it takes the loop's messages only while it waits, and at a kill it had often
    not taken the last cycle or two (a fresh clone failed so, the bridge restart's window empty)."""
    (kill,) = run.config["nodes"][node]["kills"]
    return [message for message in messages if ns_from_stamp(message.header.stamp) <= kill["time_ns"]]


def back_in_the_loop(run: RigRun, agents: tuple[str, ...] = AGENTS) -> int:
    """Run until the selector chooses one of ``agents`` again: a restarted node is back in the loop once the others'
    DDS participants have matched it, which can take seconds after it came up. The newest engine cycle then."""
    def chosen() -> int:
        return sum(run.watch.chosen[agent] for agent in agents)

    before, give_up = chosen(), run.watch.last_cycle + BACK_WITHIN
    while chosen() == before and run.watch.last_cycle < give_up:
        run.wait(until_cycle=run.watch.last_cycle + 1, progress=False)
    return run.watch.last_cycle


def recorded_until(run: RigRun, cycle: int) -> None:
    """Run until the recorder has flushed engine cycle ``cycle`` into its bag."""
    while bag_message_counts(run.plan.run_dir / "bag", [ENGINE_CYCLE_TOPIC])[ENGINE_CYCLE_TOPIC] <= cycle:
        run.wait(until_cycle=run.watch.last_cycle + 1, progress=False)


def candidate_cycles(run: FaultRun, agent: str) -> list[int]:
    """The cycles ``agent`` offered a candidate for, as the bag has them."""
    return [c.cycle for c in run.messages[CANDIDATE_TOPIC] if c.agent == agent]


def last_offered(run: FaultRun, agent: str, cycle: int) -> int:
    """The last of the consecutive cycles from ``cycle`` that the selector had ``agent``'s candidate for (its
    ``SelectorStatus.offered``): a dying agent's last candidate can reach the selector and not the recorder (a fresh
    clone failed so: TD3 chosen for a cycle whose candidate the bag lacks)."""
    def offered(k: int) -> bool:
        status = run.statuses.get(k)
        return status is not None and agent in status.candidates and \
            bool(status.offered[list(status.candidates).index(agent)])
    while offered(cycle + 1):
        cycle += 1
    return cycle


def back(run: FaultRun, agent: str, killed_at: int) -> int:
    """The first cycle the restarted ``agent`` offered a candidate for (its killed process answered engine cycle
    ``killed_at`` at the latest), as the selector (it chose it) or the recorder (the bag has it) saw first."""
    chosen = [k for k, status in run.statuses.items() if k > killed_at + 1 and status.chosen == agent]
    return min(chosen + [k for k in candidate_cycles(run, agent) if k > killed_at + 1])


# The table.

@dataclass(frozen=True)
class Fault:
    """One row of the fault matrix: where it is injected and what the bag must show of it."""

    name: str
    run: str
    """The fixture of the run that injects it."""
    begins: str
    """The event of its first faulty cycle (an engine cycle, or for an agent a decided cycle)."""
    recovered: str
    """The event from which the agents must drive again."""
    until: str = "end"
    """The event where that check ends (the next fault, or the end of the run)."""
    over: str = ""
    """The event where the fault is over; "": ``recovered`` (an agent late for good: the end, while the other
    agent drives from ``begins``)."""
    faulty_agents: tuple[str, ...] = ()
    """Agents whose candidates are invalid from ``begins`` until it is ``over``: never applied then."""
    nothing_valid: bool = False
    """No agent's candidate is valid at ``begins``: the decision for that cycle must be the fallback."""
    lost_reports: bool = False
    """Cycle reports never reach the graph: cycles after them run on the MABX's base calibration."""
    shows: tuple[tuple[str, str], ...] = ()
    """(diagnostics name, counter key or WARN/ERROR) that must show it in the bag."""


FAULTS = [
    Fault("mabx silent", "network", "silence", "silence over", lost_reports=True,
          shows=((BRIDGE, "ERROR"), (BRIDGE, "timeouts"), (VIRTUAL_MABX, "injected_silenced"))),
    Fault("20 % packet loss", "network", "loss", "loss over", until="silence", lost_reports=True,
          shows=((BRIDGE, "gaps"), (VIRTUAL_MABX, "injected_dropped"))),
    Fault("duplicates", "datagrams", "datagrams", "datagrams over", until="bridge killed",
          shows=((BRIDGE, "duplicates"), (VIRTUAL_MABX, "injected_duplicated"))),
    Fault("reordering", "datagrams", "datagrams", "datagrams over", until="bridge killed", lost_reports=True,
          shows=((BRIDGE, "reorders"), (VIRTUAL_MABX, "injected_reordered"))),
    Fault("corrupted datagrams", "datagrams", "datagrams", "datagrams over", until="bridge killed",
          lost_reports=True, shows=((BRIDGE, "bad_crc"), (VIRTUAL_MABX, "injected_corrupted"))),
    # a report is lost only if the MABX runs a cycle while no bridge listens: in lockstep it runs one on its base
    # calibration its deadline (0.5 s) after the last, and a restart quicker than that loses none
    Fault("bridge restarted", "datagrams", "bridge killed", "bridge back",
          shows=((VIRTUAL_MABX, "from_host_clock_restarts"),)),
    Fault("delays past the deadline (real time)", "timing", "delays", "delays over", until="late",
          lost_reports=True, shows=((BRIDGE, "late"), (VIRTUAL_MABX, "injected_delayed"))),
    Fault("agent late every cycle (real time)", "timing", "late", "late", until="inf", over="end",
          faulty_agents=("td3",), shows=((SELECTOR, "late_candidates_td3"), (SELECTOR, "rejected_td3_late"))),
    Fault("policy emitting infinity (real time)", "timing", "inf", "ppo back", faulty_agents=("ppo", "td3"),
          nothing_valid=True, shows=((SELECTOR, "rejected_ppo_non_finite"), (SELECTOR, "WARN"))),
    Fault("policy emitting NaN", "agents", "nan", "ppo back", until="recorder killed", faulty_agents=("ppo",),
          shows=((SELECTOR, "rejected_ppo_non_finite"),)),
    Fault("agent killed and restarted", "agents", "td3 gone", "td3 back", until="ppo replaced",
          faulty_agents=("ppo", "td3"), nothing_valid=True,
          shows=((SELECTOR, "rejected_td3_late"), (SELECTOR, "WARN"))),
]


@pytest.mark.parametrize("fault", FAULTS, ids=[fault.name for fault in FAULTS])
def test_fault_is_safe_shown_and_recovered(fault, request):
    run: FaultRun = request.getfixturevalue(fault.run)
    begins, recovered, until, over = (run.event(name) for name in (fault.begins, fault.recovered, fault.until,
                                                                     fault.over or fault.recovered))

    assert unsafe_actuations(run) == []
    assert stale_cycles_forwarded(run) == [], "a repeated, reordered or stale cycle reached the graph"
    assert commandless_cycles_not_on_base(run) == []
    lost_here = [k for k in lost_reports(run) if begins <= k < over]
    assert lost_here or not fault.lost_reports, f"no report lost from cycle {begins} to {over}"

    latency = fallback_latency(run, fault.faulty_agents, begins, over)
    assert latency == 0, f"a faulty agent drove until {latency} cycles after the fault began"
    if fault.nothing_valid:   # the first decision from the first faulty cycle on (a stalled machine may drop one)
        first = run.statuses[min(k for k in run.statuses if k >= begins)]
        assert first.chosen == FALLBACK, f"cycle {first.cycle}: {first.chosen} ({first.reason})"

    shown = {f"{name}: {key}": evidence(run, name, key) for name, key in fault.shows}
    assert all(shown.values()), f"not on /diagnostics: {shown}"
    assert crashed_nodes(run) == {}

    agent_cycle, share = recovery(run, recovered, until)
    assert agent_cycle is not None, f"no agent drove from cycle {recovered} to {until}"
    assert share >= AGENT_SHARE, f"agents drove {share:.0%} of the cycles from {agent_cycle} to {until}"
    unrecorded = sum(a.answers_cycle not in run.engine for a in run.messages[ACTUATION_TOPIC])
    print(f"{fault.name}: unsafe 0, fallback latency {latency}, reports lost {len(lost_here)}, shown {shown}, agents "
          f"drive again {agent_cycle - recovered} cycles after recovery ({share:.0%} to cycle {until}); "
          f"decisions for cycles not in the bag: {unrecorded}")


def test_killed_recorder_leaves_a_bag_that_lacks_at_most_the_last_second(agents):
    (kill,) = agents.config["nodes"]["recorder"]["kills"]
    assert (kill["signal"], kill["exit_status"]) == ("SIGKILL", -signal.SIGKILL)
    cycles = sorted(agents.engine)   # read with rosbags, after recover_bag (which cuts only a torn last record)
    assert cycles == list(range(cycles[-1] + 1)), "engine cycles missing from the killed recorder's bag"
    last_stamp_ns = ns_from_stamp(agents.engine[cycles[-1]].header.stamp)
    lost_s = (kill["time_ns"] - last_stamp_ns) / 1e9
    assert lost_s <= 1.0, f"the bag ends {lost_s:.2f} s before the kill"
    assert crashed_nodes(agents) == {}
    driven = agents.chosen_after_recorder_kill
    assert sum(driven[agent] for agent in AGENTS) >= AFTER_RECOVERY * AGENT_SHARE, driven   # the loop went on
    print(f"recorder SIGKILL: the bag opens (recover_bag cut {agents.recovered_bytes} bytes), ends at cycle "
          f"{cycles[-1]}, {kill['at_cycle'] - cycles[-1]} cycles and {lost_s:.2f} s before the kill; after it "
          f"the selector decided {dict(driven)}")
