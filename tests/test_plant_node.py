"""The plant node as a process (started as `ros2 run h2df_plant plant_node` would): GRU mode in lockstep,
its deadline fallback, replay mode, and refusal of bad input before anything is published."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rclpy
from h2df_msgs.msg import Actuation, EngineCycle
from h2df_common import signals
from h2df_common.bag import BagWriter
from h2df_common.msgtypes import message_class
from h2df_common.graph import ACTUATION_TOPIC, CYCLE_QOS, ENGINE_CYCLE_TOPIC
from rclpy.duration import Duration

from ros_processes import LatePublisher, ros_run, wait_until

pytestmark = pytest.mark.graph


class LoopPartner:
    """The other end of the loop: records every EngineCycle and answers cycle k with an Actuation for k+1, after
    ``delay_s(k)`` seconds."""

    def __init__(self, actuation_for, delay_s=lambda cycle: 0.0):
        rclpy.init()
        self.node = rclpy.create_node("test_plant_partner")
        self.cycles: list[EngineCycle] = []
        self.actuation_for = actuation_for
        self.delay_s = delay_s
        self.answers = LatePublisher(self.node.create_publisher(Actuation, ACTUATION_TOPIC, CYCLE_QOS))
        self.node.create_subscription(EngineCycle, ENGINE_CYCLE_TOPIC, self._on_cycle, CYCLE_QOS)

    def _on_cycle(self, cycle: EngineCycle) -> None:
        self.cycles.append(cycle)
        u = self.actuation_for(cycle.cycle + 1)
        if u is not None:
            message = Actuation(cycle=cycle.cycle + 1, answers_cycle=cycle.cycle, source=Actuation.SOURCE_AGENT)
            for name, value in zip(signals.ACTUATOR_FIELDS, u):
                setattr(message, name, float(value))
            self.answers.publish(message, self.delay_s(cycle.cycle))

    def spin(self) -> None:
        self.answers.spin(self.node)

    def close(self) -> None:
        self.node.destroy_node()
        rclpy.try_shutdown()


def run_plant_to_exit(parameters: dict, partner: LoopPartner, log_dir) -> int:
    """Run the plant node with ``parameters`` against ``partner`` until it exits; its exit status."""
    try:
        with ros_run("h2df_plant", "plant_node", parameters, log_dir) as process:
            assert wait_until(lambda: process.poll() is not None, 60.0, partner.spin), \
                (log_dir / "plant_node.log").read_text()
            for _ in range(20):   # what is still in flight
                partner.spin()
    finally:
        partner.close()
    return process.returncode


def sweep(cycle: int) -> np.ndarray:
    """A slow sweep of the diesel duration inside the bounds, the rest at the base calibration."""
    u = signals.BASE_CALIBRATION.copy()
    u[0] = 0.30 + 0.1 * math.sin(cycle / 20.0)
    return u


def test_gru_lockstep_applies_each_actuation_in_its_cycle(plant_dir, tmp_path):
    partner = LoopPartner(sweep)
    parameters = {"plant": str(plant_dir), "clock": "lockstep", "deadline_s": 2.0, "n_cycles": 300}
    assert run_plant_to_exit(parameters, partner, tmp_path) == 0
    cycles = partner.cycles
    assert [c.cycle for c in cycles] == list(range(300))
    for c in cycles[1:]:
        assert c.status_flags & EngineCycle.STATUS_RL_ACTIVE
        assert not c.status_flags & EngineCycle.STATUS_FALLBACK_APPLIED
        np.testing.assert_allclose([getattr(c, f) for f in signals.ACTUATOR_FIELDS], sweep(c.cycle))
    imep = np.array([c.imep_bar for c in cycles])
    diesel = np.array([c.doi_main_ms for c in cycles])
    assert np.all((imep > 1.0) & (imep < 12.0))
    assert np.corrcoef(imep[10:], diesel[10:])[0, 1] > 0.8   # more diesel, more load
    assert all(c.source == EngineCycle.SOURCE_GRU_PLANT for c in cycles)


def test_the_plant_takes_the_answer_to_its_last_cycle_before_it_exits(plant_dir, tmp_path):
    # Else the answer's writer (the selector) waits for the acknowledgement of a reader that is gone, until the
    # plant's lease ends, to stop.
    cycles, delay_s = 30, 0.2
    partner = LoopPartner(sweep, lambda cycle: delay_s if cycle == cycles - 1 else 0.0)
    parameters = {"plant": str(plant_dir), "clock": "lockstep", "deadline_s": 2.0, "n_cycles": cycles}
    try:
        with ros_run("h2df_plant", "plant_node", parameters, tmp_path) as process:
            assert wait_until(lambda: process.poll() is not None, 60.0, partner.spin)
        assert process.returncode == 0 and [c.cycle for c in partner.cycles] == list(range(cycles))
        assert not partner.answers.waiting
        # well inside the plant's lease (2 s, a reader gone is dropped 1.5 to 2 s after its last announcement)
        assert partner.answers.publisher.wait_for_all_acked(Duration(seconds=0.5))
    finally:
        partner.close()


def test_gru_lockstep_holds_the_last_actuation_after_a_missed_deadline(plant_dir, tmp_path):
    silent_after = 20
    partner = LoopPartner(lambda k: sweep(k) if k <= silent_after else None)
    parameters = {"plant": str(plant_dir), "deadline_s": 0.1, "n_cycles": 30}
    assert run_plant_to_exit(parameters, partner, tmp_path) == 0
    late = [c for c in partner.cycles if c.cycle > silent_after]
    assert [c.cycle for c in partner.cycles] == list(range(30))
    assert late and all(c.status_flags & EngineCycle.STATUS_FALLBACK_APPLIED for c in late)
    for c in late:
        np.testing.assert_allclose([getattr(c, f) for f in signals.ACTUATOR_FIELDS], sweep(silent_after))


@pytest.fixture
def recorded_bag(tmp_path):
    EngineCycleRecord = message_class("h2df_msgs/msg/EngineCycle")
    Header = message_class("std_msgs/msg/Header")
    Time = message_class("builtin_interfaces/msg/Time")
    path = tmp_path / "recorded"
    with BagWriter(path) as writer:
        writer.add_topic(ENGINE_CYCLE_TOPIC, "h2df_msgs/msg/EngineCycle")
        for k in reversed(range(100, 180)):   # written out of order: replay sorts by cycle
            writer.write(ENGINE_CYCLE_TOPIC, k * 80_000_000, EngineCycleRecord(
                header=Header(stamp=Time(sec=0, nanosec=0), frame_id="rig"), cycle=k, source=3,
                imep_bar=5.0 + k / 100, nox_ppm=500.0, soot_mg_m3=0.3, mprr_bar_per_deg=4.0,
                doi_main_ms=0.3, p2m_us=900.0, soi_main_deg=-3.0, doi_h2_ms=3.0, engine_speed_rpm=1500.0,
                h2_energy_share_pct=50.0, ca50_deg=8.0, load_request_valid=False, load_request_imep_bar=math.nan,
                status_flags=0, safety_stop_flags=0))
    return path


def test_replay_plays_the_bag_in_cycle_order_and_exits(recorded_bag, tmp_path):
    partner = LoopPartner(sweep)
    assert run_plant_to_exit({"mode": "replay", "bag": str(recorded_bag), "deadline_s": 2.0}, partner, tmp_path) == 0
    assert [c.cycle for c in partner.cycles] == list(range(100, 180))
    assert [c.imep_bar for c in partner.cycles] == pytest.approx([5.0 + k / 100 for k in range(100, 180)])
    assert all(c.source == EngineCycle.SOURCE_REPLAY for c in partner.cycles)


@pytest.mark.parametrize("parameters, message", [
    ({"plant": "/nonexistent/plant"}, "no plant artifact there"),
    ({"mode": "replay", "bag": "/nonexistent/bag"}, "not a rosbag2 bag"),
    ({"mode": "surrogate"}, "mode='surrogate'"),
    ({"clock": "sometimes", "plant": "x"}, "clock='sometimes'"),
])
def test_bad_input_exits_2_before_publishing(parameters, message, tmp_path):
    partner = LoopPartner(lambda k: None)
    assert run_plant_to_exit(parameters, partner, tmp_path) == 2
    assert message in (tmp_path / "plant_node.log").read_text()
    assert partner.cycles == []
