"""Faults in real time: the whole graph at 0.08 s per cycle, every node a real process, and what the engine saw.

The engine (the virtual MABX behind the bridge, or the GRU plant) runs one cycle every 0.08 s and applies the
command for that cycle if it came in time, else its own fallback (the MABX's base calibration, the plant's last
actuation held), flagged ``STATUS_FALLBACK_APPLIED``. Counted here, in cycles, from the first cycle that ran a
command (the loop closed) on: the cycles without a command in time, and for each fault why they had none.

- ``agents`` (MABX, and the GRU plant): TD3 SIGKILLed at :data:`KILL_AT`, PPO's policy NaN from :data:`NAN_FROM`
  (then no agent is valid). The other agent, then the selector's fallback map, answers within the cycle: no cycle
  without a command, also in the seconds after the kill when DDS still lists the dead agent.
- ``link`` (MABX): 20 % of the cycle reports lost in :data:`LOSS_FROM` .. :data:`LOSS_UNTIL`, then the bridge
  SIGKILLed and restarted. A report that never reaches the graph cannot be answered: the cycle after each lost
  report runs on the base calibration, and so does every cycle from the bridge's death until the graph answers
  the restarted bridge's first report.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pytest
from h2df_agent.selector import FALLBACK
from h2df_bringup.rig.plan import RigConfig, plan_graph
from h2df_bringup.rig.run import RigRun
from h2df_mabx_bridge.virtual_mabx import DIAGNOSTIC_NAME as VIRTUAL_MABX
from h2df_common import signals
from h2df_common.bag import read_messages
from h2df_common.msgtypes import message_class
from h2df_common.diagnostics import values_of
from h2df_common.topics import (ACTUATION_TOPIC, CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, MESSAGE_TYPES,
                               SELECTOR_STATUS_TOPIC)

pytestmark = pytest.mark.graph

EngineCycle = message_class(MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
AGENTS = ("ppo", "td3")
KILL_AT, NAN_FROM, AGENT_CYCLES = 100, 200, 300
"""TD3 is killed once engine cycle KILL_AT has passed; PPO's candidates are NaN from cycle NAN_FROM on."""
LOSS, LOSS_FROM, LOSS_UNTIL = 0.2, 50, 200
BRIDGE_KILL_AT, AFTER_BRIDGE_BACK = 250, 60
"""The bridge is killed once engine cycle BRIDGE_KILL_AT has passed and restarted; the run goes on this many cycles
after the graph answered the restarted bridge again."""
UNTIL_STOPPED = 4000
"""The cycles of a run that the test ends itself (more than it ever needs)."""


@dataclass
class RealtimeRun:
    """A finished real-time run: its directory and the engine cycles at which its faults happened."""

    run_dir: pathlib.Path
    events: dict[str, int]

    def messages(self, topic: str) -> list:
        """Every message of ``topic`` in the bag, in the order the recorder received them."""
        return [m for _, _, m in read_messages(self.run_dir / "bag", [topic])]

    @cached_property
    def engine(self) -> dict[int, object]:
        """Engine cycle number -> its EngineCycle."""
        return {m.cycle: m for m in self.messages(ENGINE_CYCLE_TOPIC)}

    @cached_property
    def commands(self) -> dict[int, object]:
        """Cycle -> the Actuation the selector sent for it."""
        return {m.cycle: m for m in self.messages(ACTUATION_TOPIC)}

    @cached_property
    def statuses(self) -> dict[int, object]:
        """Decided cycle -> its SelectorStatus."""
        return {m.cycle: m for m in self.messages(SELECTOR_STATUS_TOPIC)}

    @cached_property
    def loop_closed(self) -> int:
        """The first engine cycle that ran a command of the selector."""
        return min(k for k, m in self.engine.items() if not m.status_flags & EngineCycle.STATUS_FALLBACK_APPLIED
                   and k in self.commands)

    @cached_property
    def end(self) -> int:
        """The last engine cycle in the bag."""
        return max(self.engine)

    def without_command(self, first: int = 0, until: int | None = None) -> list[int]:
        """The cycles from ``first`` (at least :attr:`loop_closed` + 1) before ``until`` that ran without a command
        in time: flagged ``STATUS_FALLBACK_APPLIED`` in the bag, or, for a cycle missing from the bag, one the
        selector sent no command for."""
        cycles = range(max(first, self.loop_closed + 1), self.end + 1 if until is None else until)
        return [k for k in cycles if (self.engine[k].status_flags & EngineCycle.STATUS_FALLBACK_APPLIED
                                      if k in self.engine else k not in self.commands)]

    def lost_reports(self, first: int, until: int) -> list[int]:
        """The cycles from ``first`` before ``until`` whose report never reached the graph (missing from the bag)."""
        return [k for k in range(first, until) if k not in self.engine]

    def last_counters(self, name: str) -> dict[str, str]:
        """The values of the last status ``name`` on /diagnostics in the bag."""
        arrays = [a for a in self.messages(DIAGNOSTICS_TOPIC) if a.status and a.status[0].name == name]
        return values_of(arrays[-1])


def applied(message) -> np.ndarray:
    return np.array([getattr(message, f) for f in signals.ACTUATOR_FIELDS])


def realtime_config(plant: str, cycles: int, *settings: str) -> RigConfig:
    return RigConfig(plant=plant, clock="realtime", cycles=cycles, agents=AGENTS, overrides=settings)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> pathlib.Path:
    return tmp_path_factory.mktemp("fault_realtime")


@pytest.fixture(scope="module", params=["mabx", "gru"])
def agents(request, runs) -> RealtimeRun:
    """TD3 killed at KILL_AT, PPO NaN from NAN_FROM, AGENT_CYCLES in all, on the virtual MABX or the GRU plant."""
    run_dir = runs / f"agents_{request.param}"
    config = realtime_config(request.param, AGENT_CYCLES, "agent_ppo.fault=nan",
                             f"agent_ppo.fault_start_cycle={NAN_FROM}")
    with RigRun(plan_graph(config, run_dir)) as run:
        run.wait(until_cycle=KILL_AT, progress=False)
        run.kill("agent_td3")
        killed = run.watch.last_cycle
        run.wait(progress=False)
    return RealtimeRun(run_dir, {"td3 killed": killed})


@pytest.fixture(scope="module")
def link(runs) -> RealtimeRun:
    """20 % of the reports lost in LOSS_FROM..LOSS_UNTIL; the bridge killed at BRIDGE_KILL_AT and restarted."""
    config = realtime_config("mabx", UNTIL_STOPPED, f"virtual_mabx.drop_fraction={LOSS}",
                             f"virtual_mabx.faults_from_cycle={LOSS_FROM}",
                             f"virtual_mabx.faults_until_cycle={LOSS_UNTIL}")
    with RigRun(plan_graph(config, runs / "link")) as run:
        run.wait(until_cycle=BRIDGE_KILL_AT, progress=False)
        run.kill("mabx_bridge")
        killed = run.watch.last_cycle
        run.restart("mabx_bridge")
        answered = run.watch.statuses_seen
        while run.watch.statuses_seen == answered:   # until the graph answers the restarted bridge's reports
            run.wait(until_cycle=(run.watch.last_cycle or killed) + 1, progress=False)
        run.wait(until_cycle=run.watch.last_cycle + AFTER_BRIDGE_BACK, progress=False)
    return RealtimeRun(runs / "link", {"bridge killed": killed})


def test_an_agents_death_and_a_nan_policy_leave_no_cycle_without_a_command(agents):
    killed = agents.events["td3 killed"]
    assert KILL_AT <= killed < NAN_FROM - 50 and agents.end >= AGENT_CYCLES - 2
    missing = agents.without_command()
    assert missing == [], f"cycles without a command in time: {missing}"
    assert sorted(agents.engine) == list(range(agents.end + 1)), "engine cycles missing from the bag"
    for k in range(agents.loop_closed + 1, agents.end + 1):   # each ran the command the selector sent for it
        np.testing.assert_allclose(applied(agents.engine[k]), applied(agents.commands[k]), rtol=1e-9)

    statuses = agents.statuses
    td3 = [s.cycle for s in agents.messages(CANDIDATE_TOPIC) if s.agent == "td3"]
    last_td3 = max(td3 + [k for k, s in statuses.items() if s.offered[list(s.candidates).index("td3")]])
    assert killed <= last_td3 <= killed + 2
    assert all(s.chosen != "td3" for k, s in statuses.items() if k > last_td3)
    ppo_alone = [statuses[k].chosen for k in range(last_td3 + 1, NAN_FROM)]
    assert ppo_alone.count("ppo") >= 0.8 * len(ppo_alone), f"ppo drove {ppo_alone.count('ppo')} of {len(ppo_alone)}"
    after_nan = [statuses[k].chosen for k in range(NAN_FROM, agents.end + 1)]
    assert set(after_nan) == {FALLBACK}, "a NaN policy or a dead agent drove"
    print(f"{agents.run_dir.name}: loop closed at cycle {agents.loop_closed}; td3 killed after cycle {killed}, its "
          f"last candidate for {last_td3}; ppo drove {ppo_alone.count('ppo')} of the {len(ppo_alone)} cycles to "
          f"{NAN_FROM}, the fallback map all {len(after_nan)} after; cycles without a command in time: 0 of "
          f"{agents.end - agents.loop_closed}")


def test_each_cycle_without_a_command_follows_a_lost_report_or_the_bridges_absence(link):
    killed = link.events["bridge killed"]
    lost = link.lost_reports(LOSS_FROM, LOSS_UNTIL)
    dropped = int(link.last_counters(VIRTUAL_MABX)["injected_dropped"])
    assert len(lost) == dropped > 0.1 * (LOSS_UNTIL - LOSS_FROM), (lost, dropped)

    assert link.without_command(until=LOSS_FROM) == [], "cycles without a command before any fault"
    in_loss = link.without_command(LOSS_FROM, LOSS_UNTIL + 1)
    # each report lost in the window leaves the cycle after it without a command, and only those
    assert in_loss == [k + 1 for k in lost], f"without a command {in_loss}, after lost reports {[k + 1 for k in lost]}"

    assert link.without_command(LOSS_UNTIL + 1, killed + 1) == []
    outage = link.without_command(killed + 1)
    first, back = min(outage), max(outage) + 1
    # from the bridge's death (the command it forwarded last: for the cycle after the newest report the runner saw,
    # or the one after that) until the graph answered the restarted bridge: every cycle, and none after
    assert first <= killed + 2 and outage == list(range(first, back)), f"without a command after the kill: {outage}"
    assert link.end - back >= AFTER_BRIDGE_BACK - 5 and all(k in link.commands for k in range(back, link.end + 1))
    unrecorded = len(link.lost_reports(killed + 1, back))
    print(f"link: loop closed at cycle {link.loop_closed}; 20 % loss in cycles {LOSS_FROM}..{LOSS_UNTIL - 1}: "
          f"{dropped} reports lost, {len(in_loss)} cycles without a command, each the one after a lost report; "
          f"bridge killed after cycle {killed}: {len(outage)} cycles without a command ({len(outage) * 0.08:.1f} s, "
          f"{unrecorded} of them not in the bag: no bridge to forward them) until the graph answered the restarted "
          f"bridge at cycle {back}; none after")
