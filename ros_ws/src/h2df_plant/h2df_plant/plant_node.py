"""The plant node: the engine as the graph sees it, one ``EngineCycle`` per cycle.

``ros2 run h2df_plant plant_node`` with parameters:

- ``mode``: ``gru`` (the learned GRU surrogate of ``plant``) or ``replay`` (the
  ``EngineCycle`` stream of ``bag``, in cycle order, for regression runs).
- ``clock``: ``realtime`` ticks every 0.08 s and applies whatever actuation
  arrived for it (as the MABX does); ``lockstep`` publishes cycle k, waits for the
  ``Actuation`` for cycle k+1 up to ``deadline_s``, and then runs cycle k+1.
  Either way a cycle without its actuation in time applies the documented
  fallback: the last applied actuation is held and the cycle carries
  ``STATUS_FALLBACK_APPLIED`` (``cycles_without_actuation`` on /diagnostics);
  an actuation for a cycle that ran already is ignored (``ignored_actuations``).
- ``noise_std``: standard deviation of measurement noise on [IMEP, NOx, soot,
  MPRR] in message units (gru mode), ``seed`` its seed.
- ``n_cycles``: stop after this many cycles (0: run until stopped); the node
  then exits with status 0, once the answer to its last cycle came (the
  actuation for the cycle after it, which it does not run) or that cycle's
  time passed (lockstep: ``deadline_s``; real time: one tick), so that the
  one who answered is not left waiting for its acknowledgement (a replay ends
  the same way, at the cycle the bag does not have).
- ``min_subscribers``, ``wait_for_recorder``, ``start_timeout_s``: the first
  cycle waits until this many subscribers listen to ``h2df/engine_cycle`` and,
  with ``wait_for_recorder`` (``config/rig.yaml`` sets it), until the recorder
  matched every publisher of the graph (:class:`h2df_common.graph.StartGate`).

A bad artifact or bag is reported in one line and the node exits with status 2
before anything is published.
"""

from __future__ import annotations

import math

import numpy as np
from h2df_msgs.msg import Actuation, EngineCycle
from rclpy.node import Node

from h2df_common import signals
from h2df_common.diagnostics import OK, WARN, Health
from h2df_common.graph import (ACTUATION_TOPIC, CYCLE_QOS, ENGINE_CYCLE_TOPIC, DiagnosticsPublisher, StartGate,
                              StartGateSettings, check_parameters, create_publisher, create_subscription,
                              declare_parameter, finish, run_node)
from h2df_plant.gru import DEFAULT_PLANT_DIR, load_plant
from h2df_plant.plant_core import BagReplay, CycleRecord, GruPlantSimulation

MODES = {"gru": EngineCycle.SOURCE_GRU_PLANT, "replay": EngineCycle.SOURCE_REPLAY}
CLOCKS = ("realtime", "lockstep")


def engine_cycle_message(record: CycleRecord, source: int, frame_id: str, stamp) -> EngineCycle:
    """The ``EngineCycle`` message of a record."""
    message = EngineCycle(cycle=record.cycle, source=source, status_flags=record.status_flags,
                          safety_stop_flags=record.safety_stop_flags,
                          engine_speed_rpm=float(record.engine_speed_rpm),
                          h2_energy_share_pct=float(record.h2_energy_share_pct), ca50_deg=float(record.ca50_deg),
                          load_request_valid=not math.isnan(record.load_request_imep_bar),
                          load_request_imep_bar=float(record.load_request_imep_bar))
    message.header.stamp = stamp
    message.header.frame_id = frame_id
    for name, value in zip(signals.OUTPUT_FIELDS, record.outputs):
        setattr(message, name, float(value))
    for name, value in zip(signals.ACTUATOR_FIELDS, record.applied):
        setattr(message, name, float(value))
    return message


class PlantNode(Node):
    """Publishes ``EngineCycle`` on ``/h2df/engine_cycle`` and applies ``Actuation`` from ``/h2df/actuation``."""

    def __init__(self) -> None:
        super().__init__("plant")
        mode = declare_parameter(self, "mode", "gru", "gru | replay")
        plant_path = declare_parameter(self, "plant", str(DEFAULT_PLANT_DIR),
                                       "plant artifact directory (mode gru); default: the shipped GRU")
        bag_path = declare_parameter(self, "bag", "", "bag with EngineCycle messages (mode replay)")
        self._clock_mode = declare_parameter(self, "clock", "lockstep", "realtime | lockstep")
        self._deadline_s = declare_parameter(self, "deadline_s", 0.2, "lockstep: longest wait for the next "
                                             "actuation, s", bounds=(0.001, 60.0))
        noise_std = declare_parameter(self, "noise_std", [0.0, 0.0, 0.0, 0.0],
                                      "output noise std [IMEP bar, NOx ppm, soot mg/m3, MPRR bar/deg]")
        seed = declare_parameter(self, "seed", 0, "seed of the output noise", bounds=(0, None))
        self._n_cycles = declare_parameter(self, "n_cycles", 0, "stop after this many cycles (0: run until stopped)",
                                           bounds=(0, None))
        self._frame_id = declare_parameter(self, "frame_id", "h2df_plant", "header frame_id")
        gate = StartGateSettings.declare(self, ENGINE_CYCLE_TOPIC)
        check_parameters(self)

        if mode not in MODES:
            raise ValueError(f"parameter mode={mode!r}; use one of {', '.join(MODES)}")
        if self._clock_mode not in CLOCKS:
            raise ValueError(f"parameter clock={self._clock_mode!r}; use one of {', '.join(CLOCKS)}")
        if mode == "gru":
            self._source = GruPlantSimulation(load_plant(plant_path), noise_std=np.array(noise_std), seed=seed)
        else:
            if not bag_path:
                raise ValueError("mode:=replay needs bag:=<bag directory>")
            self._source = BagReplay(bag_path)
        self._source_id = MODES[mode]

        self._publisher = create_publisher(self, EngineCycle, ENGINE_CYCLE_TOPIC, CYCLE_QOS)
        self._diagnostics = DiagnosticsPublisher(self, "h2df_plant: plant", self._frame_id)
        create_subscription(self, Actuation, ACTUATION_TOPIC, self._on_actuation, CYCLE_QOS)
        self._pending: Actuation | None = None
        self._last_cycle: int | None = None
        self._published = 0
        self._fallback_cycles = 0
        self._ignored_actuations = 0
        self._tick_timer = None
        self._gate = StartGate(self, self._publisher, self._start, gate)
        self.create_timer(1.0, self.publish_status)
        self.get_logger().info(f"mode {mode}, clock {self._clock_mode}; cycle 0 once the graph is ready")

    def _start(self) -> None:
        period = signals.CYCLE_TIME_S if self._clock_mode == "realtime" else self._deadline_s
        self._tick_timer = self.create_timer(period, self._on_tick)
        self._run_cycle(None)

    def _on_actuation(self, actuation: Actuation) -> None:
        """Keep the actuation for the next cycle (in lockstep run that cycle now); one for another cycle, a cycle
        that ran already, is late: ignored and counted, as the MABX does."""
        expected = None if self._last_cycle is None else self._last_cycle + 1
        if expected is None or actuation.cycle != expected:
            self._ignored_actuations += 1
        elif self._clock_mode == "realtime":
            self._pending = actuation   # applied when the cycle's tick comes
        else:
            self._pending = actuation
            self._run_cycle(self._take_pending())
            self._tick_timer.reset()   # the deadline of the next cycle starts now

    def _take_pending(self) -> np.ndarray | None:
        if self._pending is None:
            return None
        u = np.array([getattr(self._pending, f) for f in signals.ACTUATOR_FIELDS])
        self._pending = None
        return u

    def _on_tick(self) -> None:
        """Real time: the cycle ends now. Lockstep: the deadline passed without an actuation."""
        u = self._take_pending()
        if u is None and self._last_cycle is not None and not self._ran_all_cycles():
            self._fallback_cycles += 1
        self._run_cycle(u)

    def _ran_all_cycles(self) -> bool:
        return bool(self._n_cycles) and self._published >= self._n_cycles

    def _run_cycle(self, u: np.ndarray | None) -> None:
        """Run the next cycle with the actuation ``u`` (``None``: hold the last one) and publish it; after the
        last cycle (``n_cycles`` run, or the bag's end) finish instead."""
        if self._ran_all_cycles():
            self.get_logger().info(f"published {self._published} cycles; done")
            self._finish()
            return
        if u is not None and not np.all(np.isfinite(u)):
            self.get_logger().warning(f"non-finite actuation {u} ignored; holding the last one")
            self._ignored_actuations += 1
            u = None
        record = self._source.advance(u)
        if record is None:
            self.get_logger().info(f"replay finished after {self._published} cycles")
            self._finish()
            return
        self._publisher.publish(engine_cycle_message(record, self._source_id, self._frame_id,
                                                     self.get_clock().now().to_msg()))
        self._last_cycle = record.cycle
        self._published += 1

    def _finish(self) -> None:
        self.publish_status()
        if self._tick_timer is not None:
            self._tick_timer.cancel()
        finish(self)

    def publish_status(self) -> None:
        """The plant's counters on /diagnostics now (once a second, and once more as it stops)."""
        waiting = None if self._gate.open else self._gate.waiting_for()
        self._diagnostics.publish(Health(
            OK if waiting is None else WARN, "running" if waiting is None else f"waiting for {waiting}",
            {"cycles_published": self._published, "last_cycle": self._last_cycle,
             "cycles_without_actuation": self._fallback_cycles, "ignored_actuations": self._ignored_actuations}))


def main(args: list[str] | None = None) -> None:
    run_node(PlantNode, args, last_status=PlantNode.publish_status)


if __name__ == "__main__":
    main()
