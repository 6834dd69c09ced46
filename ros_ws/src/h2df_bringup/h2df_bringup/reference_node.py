"""The reference node: publishes the load request (IMEP reference) for each engine cycle.

``ros2 run h2df_bringup reference_node`` with parameters:

- ``source``: ``generated`` (random steps and ramps, seeded), ``csv`` (a load cycle file) or
  ``bag`` (the load requests of a recorded run, by cycle).
- ``csv_path``: the CSV file for ``source:=csv`` (a column ``imep_ref_bar``, one row per cycle or at the times of a
  column ``time_s``; other columns are ignored: ``h2df_agent.reference.read_load_cycle_csv``).
- ``bag``: the bag directory for ``source:=bag``: its ``LoadReference`` stream on
  ``/h2df/reference`` or, if it has none, the bench's request in its ``EngineCycle`` stream
  (:func:`h2df_agent.reference.read_bag_reference`).
- ``n_cycles``, ``seed``: length and seed of the generated reference.
- ``period_s``: 0 (default) answers each ``EngineCycle`` k with the reference for
  cycle k+1, so it follows the plant in real time and in lockstep; a positive
  period publishes cycles 0, 1, 2, ... on a timer of its own.
- ``lead_cycles``: with ``period_s:=0``, engine cycle k is answered with every
  request up to cycle k + ``lead_cycles`` not sent yet, each once. 1 (default)
  sends the one for k+1; 2 sends the one for k+2, so that the request for k+1
  is out before engine cycle k arrives and the agents and the selector need not
  wait for this node each cycle (the first engine cycle gets k+1 and k+2 at once;
  a counter that jumps or goes back starts again from k+1).

After the last cycle of the reference it keeps requesting the last value. A reference that asks for loads outside
the 3 to 9 bar the shipped policies were trained on is warned about as the node starts
(:func:`h2df_agent.reference.outside_trained_range`).
"""

from __future__ import annotations

import numpy as np
from h2df_agent.reference import (generate_load_reference, outside_trained_range, read_bag_reference,
                                  read_load_cycle_csv)
from h2df_msgs.msg import EngineCycle, LoadReference
from h2df_common.graph import (CYCLE_QOS, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, check_parameters, create_publisher,
                               create_subscription, declare_parameter, run_node)
from rclpy.node import Node

SOURCES = {"generated": LoadReference.ORIGIN_GENERATED, "csv": LoadReference.ORIGIN_CSV,
           "bag": LoadReference.ORIGIN_BAG}


class ReferenceNode(Node):
    """Publishes ``LoadReference`` on ``/h2df/reference``, one per cycle."""

    def __init__(self) -> None:
        super().__init__("reference")
        source = declare_parameter(self, "source", "generated", "generated | csv | bag")
        csv_path = declare_parameter(self, "csv_path", "", "load cycle CSV (column imep_ref_bar) for source:=csv")
        bag_path = declare_parameter(self, "bag", "", "recorded bag directory for source:=bag")
        n_cycles = declare_parameter(self, "n_cycles", 5000, "cycles of the generated reference", bounds=(1, None))
        seed = declare_parameter(self, "seed", 0, "seed of the generated reference", bounds=(0, None))
        period_s = declare_parameter(self, "period_s", 0.0, "0: answer each engine cycle k with cycle k+1; "
                                     ">0: publish on a timer, s", bounds=(0.0, None))
        self._lead_cycles = declare_parameter(self, "lead_cycles", 1, "answer engine cycle k with the requests up "
                                              "to cycle k + lead_cycles (1: cycle k+1 only)", bounds=(1, None))
        check_parameters(self)

        if source not in SOURCES:
            raise ValueError(f"parameter source={source!r}; use one of {', '.join(SOURCES)}")
        if source == "csv":
            if not csv_path:
                raise ValueError("source:=csv needs csv_path:=<file with column imep_ref_bar>")
            self._reference = read_load_cycle_csv(csv_path)
        elif source == "bag":
            if not bag_path:
                raise ValueError("source:=bag needs bag:=<bag directory with /h2df/reference or bench requests>")
            self._reference = read_bag_reference(bag_path)
        else:
            self._reference = generate_load_reference(n_cycles, np.random.default_rng(seed))
        self._origin = SOURCES[source]
        self._publisher = create_publisher(self, LoadReference, REFERENCE_TOPIC, CYCLE_QOS)
        self._next_cycle: int | None = 0 if period_s > 0.0 else None
        """The next cycle whose request is not out yet (None: before the first engine cycle)."""
        if period_s > 0.0:
            self.create_timer(period_s, self._on_timer)
        else:
            create_subscription(self, EngineCycle, ENGINE_CYCLE_TOPIC, self._on_engine_cycle, CYCLE_QOS)
        self.get_logger().info(
            f"{source} reference of {len(self._reference)} cycles, "
            f"{self._reference.min():.2f}..{self._reference.max():.2f} bar")
        if warning := outside_trained_range(self._reference):
            self.get_logger().warning(warning)

    def _publish(self, cycle: int) -> None:
        message = LoadReference()
        message.header.stamp = self.get_clock().now().to_msg()
        message.cycle = cycle
        message.origin = self._origin
        message.imep_ref_bar = float(self._reference[min(cycle, len(self._reference) - 1)])
        self._publisher.publish(message)

    def _on_engine_cycle(self, cycle: EngineCycle) -> None:
        last = cycle.cycle + self._lead_cycles
        if self._next_cycle is None or not cycle.cycle + 1 <= self._next_cycle <= last + 1:
            self._next_cycle = cycle.cycle + 1   # the first cycle, or a counter that jumped or went back
        for k in range(self._next_cycle, last + 1):
            self._publish(k)
        self._next_cycle = last + 1

    def _on_timer(self) -> None:
        self._publish(self._next_cycle)
        self._next_cycle += 1


def main(args: list[str] | None = None) -> None:
    run_node(ReferenceNode, args)


if __name__ == "__main__":
    main()
