"""A closed-loop episode written into a rosbag2 bag cycle by cycle, as the node graph publishes it."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from h2df_agent.selector import Decision
from h2df_common import signals
from h2df_common.bag import BagWriter
from h2df_common.msgtypes import message_class
from h2df_common.stamps import stamp_from_ns
from h2df_common.topics import ACTUATION_TOPIC, ENGINE_CYCLE_TOPIC, MESSAGE_TYPES, REFERENCE_TOPIC

from h2df_training.rollout import Rollout

EngineCycle = message_class(MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
Actuation = message_class(MESSAGE_TYPES[ACTUATION_TOPIC])
LoadReference = message_class(MESSAGE_TYPES[REFERENCE_TOPIC])
Header = message_class("std_msgs/msg/Header")

CYCLE_NS = round(signals.CYCLE_TIME_S * 1e9)


def declare_episode_topics(bag: BagWriter) -> None:
    """Declare the three topics :func:`write_episode` writes."""
    for topic in (REFERENCE_TOPIC, ENGINE_CYCLE_TOPIC, ACTUATION_TOPIC):
        bag.add_topic(topic, MESSAGE_TYPES[topic])


def write_episode(bag: BagWriter, rollout: Rollout, index: int, agent: str, frame_id: str,
                  reference_origin: int, source: int, first_cycle: int = 0,
                  decisions: Sequence[Decision] | None = None) -> int:
    """Write episode ``index`` cycle by cycle into ``bag`` (topics declared); return the next free cycle number.

    Cycle ``first_cycle`` is the settled start; cycle ``first_cycle + t + 1``
    is index t of the rollout. Per cycle k: its ``LoadReference`` and the
    ``Actuation`` for it (answering k - 1), stamped at the start of k, and the
    ``EngineCycle`` (measured outputs, applied actuation), stamped at its end,
    as the node graph publishes them. The actuation's source is ``agent``,
    or with ``decisions`` (the selector's, one per index) each decision's
    source and agent, as the selector node publishes them.
    """
    share = rollout.h2_energy_share_pct
    reference = np.concatenate([rollout.reference[index, :1], rollout.reference[index]])
    measured = np.concatenate([rollout.start_measured[index][None], rollout.measured[index]])
    applied = np.concatenate([rollout.start_applied[index][None], rollout.applied[index]])
    for t in range(rollout.cycles + 1):
        cycle = first_cycle + t
        start_ns, end_ns = cycle * CYCLE_NS, (cycle + 1) * CYCLE_NS
        bag.write(REFERENCE_TOPIC, start_ns, LoadReference(
            header=Header(stamp=stamp_from_ns(start_ns), frame_id=frame_id), cycle=cycle, origin=reference_origin,
            imep_ref_bar=float(reference[t])))
        if t > 0:
            decision = decisions[t - 1] if decisions is not None else None
            bag.write(ACTUATION_TOPIC, start_ns, Actuation(
                header=Header(stamp=stamp_from_ns(start_ns), frame_id=frame_id), cycle=cycle, answers_cycle=cycle - 1,
                source=Actuation.SOURCE_AGENT if decision is None else decision.source,
                agent=agent if decision is None else decision.agent,
                **{f: float(v) for f, v in zip(signals.ACTUATOR_FIELDS, applied[t])},
                shield_flags=int(rollout.shield_flags[index, t - 1])))
        bag.write(ENGINE_CYCLE_TOPIC, end_ns, EngineCycle(
            header=Header(stamp=stamp_from_ns(end_ns), frame_id=frame_id), cycle=cycle, source=source,
            **{f: float(v) for f, v in zip(signals.OUTPUT_FIELDS, measured[t])},
            **{f: float(v) for f, v in zip(signals.ACTUATOR_FIELDS, applied[t])},
            engine_speed_rpm=signals.ENGINE_SPEED_RPM,
            h2_energy_share_pct=float(share[index, t - 1]) if share is not None and t > 0 else float("nan"),
            ca50_deg=float("nan"), load_request_valid=False, load_request_imep_bar=float("nan"),
            status_flags=EngineCycle.STATUS_RL_ACTIVE if t > 0 else 0, safety_stop_flags=0))
    return first_cycle + rollout.cycles + 1
