"""Two processes exchange h2df_msgs over DDS: the reference node started as `ros2 run` would, and this test."""

from __future__ import annotations

import numpy as np
import pytest
import rclpy
from h2df_agent.reference import generate_load_reference
from h2df_msgs.msg import EngineCycle, LoadReference
from h2df_common.graph import CYCLE_QOS, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC

from ros_processes import find_executable, ros_run, wait_until


def test_reference_node_is_found_through_the_ament_index():
    path = find_executable("h2df_bringup", "reference_node")
    assert path.parts[-3:] == ("lib", "h2df_bringup", "reference_node")
    assert "install" in path.parts


@pytest.mark.graph
def test_reference_node_answers_engine_cycles_with_the_seeded_reference(tmp_path):
    expected = generate_load_reference(300, np.random.default_rng(7))
    rclpy.init()
    node = rclpy.create_node("test_reference_listener")
    received: dict[int, LoadReference] = {}
    node.create_subscription(LoadReference, REFERENCE_TOPIC, lambda m: received.setdefault(m.cycle, m), CYCLE_QOS)
    cycles = node.create_publisher(EngineCycle, ENGINE_CYCLE_TOPIC, CYCLE_QOS)
    try:
        with ros_run("h2df_bringup", "reference_node", {"n_cycles": 300, "seed": 7}, log_dir=tmp_path) as process:
            spin = lambda: rclpy.spin_once(node, timeout_sec=0.05)  # noqa: E731
            # Publish engine cycles until the node has matched and answered the first one.
            probe = EngineCycle(cycle=0)
            assert wait_until(lambda: (cycles.publish(probe) or 1 in received), 30.0, spin), \
                (tmp_path / "reference_node.log").read_text()
            for k in range(1, 50):
                cycles.publish(EngineCycle(cycle=k, imep_bar=6.0))
            assert wait_until(lambda: all(c in received for c in range(1, 51)), 10.0, spin)
            assert process.poll() is None
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    for cycle in range(1, 51):
        assert received[cycle].imep_ref_bar == expected[cycle]
        assert received[cycle].origin == LoadReference.ORIGIN_GENERATED


@pytest.mark.graph
def test_reference_node_rejects_a_bad_source_before_publishing(tmp_path):
    with ros_run("h2df_bringup", "reference_node", {"source": "wave"}, log_dir=tmp_path) as process:
        assert process.wait(30) == 2
    assert "source='wave'" in (tmp_path / "reference_node.log").read_text()
