"""Node parameters as `ros2 param describe` and `ros2 param set` see them, through rclpy's parameter services: each
declared with its description, range and read-only flag, a set outside the range refused at set time."""

from __future__ import annotations

import math

import pytest
import rclpy
from h2df_common.graph import declare_parameter
from rcl_interfaces.srv import DescribeParameters, SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from ros_processes import ros_run, wait_until


class ParameterServices:
    """A client node calling one node's parameter services, as `ros2 param` does; ``executor`` spins them all."""

    def __init__(self, node_name: str, executor: SingleThreadedExecutor) -> None:
        self.node = rclpy.create_node("test_parameter_client")
        self.executor = executor
        executor.add_node(self.node)
        self._setter = self.node.create_client(SetParameters, f"/{node_name}/set_parameters")
        self._describer = self.node.create_client(DescribeParameters, f"/{node_name}/describe_parameters")

    def _call(self, client, request):
        assert client.wait_for_service(timeout_sec=30.0)
        future = client.call_async(request)
        assert wait_until(future.done, 10.0, lambda: self.executor.spin_once(timeout_sec=0.02))
        return future.result()

    def set(self, name: str, value):
        """`ros2 param set`: the result, ``successful`` and ``reason``."""
        request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return self._call(self._setter, request).results[0]

    def describe(self, name: str):
        """`ros2 param describe`: the descriptor."""
        return self._call(self._describer, DescribeParameters.Request(names=[name])).descriptors[0]


@pytest.fixture
def executor():
    rclpy.init()
    executor = SingleThreadedExecutor()
    yield executor
    executor.shutdown()
    rclpy.try_shutdown()


def test_a_dynamic_parameter_with_a_range_refuses_a_value_outside_it_at_set_time(executor):
    node = rclpy.create_node("test_parameter_host")
    executor.add_node(node)
    assert declare_parameter(node, "gain", 0.5, "a gain the node applies at once", bounds=(0.0, 1.0),
                             dynamic=True) == 0.5
    assert declare_parameter(node, "count", 3, "a count fixed at start", bounds=(1, None)) == 3
    services = ParameterServices("test_parameter_host", executor)

    for refused in (1.5, -0.1, math.nan):
        result = services.set("gain", refused)
        assert not result.successful and "out of range" in result.reason
    assert services.set("gain", 0.75).successful and node.get_parameter("gain").value == 0.75
    assert services.set("gain", 1.0).successful                     # the bounds are inclusive
    result = services.set("count", 5)
    assert not result.successful and "read-only" in result.reason and node.get_parameter("count").value == 3

    gain = services.describe("gain")
    assert gain.description == "a gain the node applies at once" and not gain.read_only
    assert [(r.from_value, r.to_value) for r in gain.floating_point_range] == [(0.0, 1.0)]
    count = services.describe("count")
    assert count.read_only and count.integer_range[0].from_value == 1


@pytest.mark.graph
def test_a_node_declares_its_parameters_described_ranged_and_read_only_but_force(executor, tmp_path):
    services = ParameterServices("selector", executor)
    with ros_run("h2df_agent", "selector_node", {"agents": ["ppo"]}, tmp_path) as selector:
        deadline = services.describe("deadline_s")
        assert deadline.read_only and "longest wait" in deadline.description
        assert [(r.from_value, r.to_value) for r in deadline.floating_point_range] == [(0.001, 10.0)]
        margin = services.describe("margin")
        assert [(r.from_value, r.to_value) for r in margin.floating_point_range] == [(0.0, 1.0)]
        force = services.describe("force")
        assert not force.read_only and "settable at run time" in force.description
        result = services.set("deadline_s", 20.0)
        assert not result.successful and "read-only" in result.reason
        assert services.set("force", "fallback").successful
        assert selector.poll() is None
