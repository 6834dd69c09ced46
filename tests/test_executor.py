"""The executor every h2df node spins: each wait runs every callback ready, a stop leaves the rest for later, errors
and shutdowns reach the caller, and the parameter services still answer."""

from __future__ import annotations

import threading
import time

import pytest
import rclpy
from rcl_interfaces.msg import Parameter as ParameterMessage
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Int32

from h2df_common.executor import LeanExecutor
from h2df_common.graph import CYCLE_QOS, DRAIN_QUIET_S, _settle, create_subscription


@pytest.fixture
def context():
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    context.try_shutdown()


@pytest.fixture
def node(context):
    node = rclpy.create_node("test_lean_executor", context=context)
    yield node
    node.destroy_node()


@pytest.fixture
def executor(context, node):
    executor = LeanExecutor(context=context)
    executor.add_node(node)
    yield executor
    executor.shutdown()


def spin_until(executor: LeanExecutor, condition, timeout_s: float = 10.0) -> bool:
    end_s = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < end_s:
        executor.run_ready(timeout_sec=0.05)
    return condition()


def set_force(value: str) -> SetParameters.Request:
    """A request to set the string parameter ``force`` to ``value``."""
    parameter_value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    return SetParameters.Request(parameters=[ParameterMessage(name="force", value=parameter_value)])


def test_one_wait_runs_every_callback_that_is_ready(node, executor):
    ran = []
    guards = [node.create_guard_condition(lambda k=k: ran.append(f"guard {k}")) for k in range(2)]
    node.create_timer(0.001, lambda: ran.append("timer"))
    time.sleep(0.01)
    for guard in guards:
        guard.trigger()
    assert executor.run_ready(timeout_sec=1.0) == 3
    assert ran == ["timer", "guard 0", "guard 1"]   # rclpy's order: timers first


def test_a_stop_leaves_the_callbacks_not_yet_run_for_the_next_wait(node, executor):
    ran = []
    guards = [node.create_guard_condition(lambda k=k: ran.append(k)) for k in range(3)]
    for guard in guards:
        guard.trigger()
    assert executor.run_ready(timeout_sec=1.0, stop=lambda: len(ran) >= 1) == 1
    assert ran == [0]
    assert executor.run_ready(timeout_sec=1.0) == 2
    assert ran == [0, 1, 2]


def test_every_message_is_taken_in_the_order_published(node, executor):
    received = []
    node.create_subscription(Int32, "/test_lean_executor/numbers", lambda m: received.append(m.data), CYCLE_QOS)
    publisher = node.create_publisher(Int32, "/test_lean_executor/numbers", CYCLE_QOS)
    assert spin_until(executor, lambda: publisher.get_subscription_count() == 1)
    for k in range(50):
        publisher.publish(Int32(data=k))
    assert spin_until(executor, lambda: len(received) == 50)
    assert received == list(range(50))


@pytest.mark.parametrize("entity", ["timer", "guard condition"])
def test_an_error_in_a_callback_reaches_the_caller(node, executor, entity):
    def fail():
        raise ValueError(f"{entity} failed")
    if entity == "timer":
        node.create_timer(0.001, fail)
        time.sleep(0.01)
    else:
        node.create_guard_condition(fail).trigger()
    with pytest.raises(ValueError, match=f"{entity} failed"):
        executor.run_ready(timeout_sec=1.0)


def test_a_timer_cancelled_by_an_earlier_callback_of_the_same_wait_is_not_called(node, executor):
    ran = []
    later = None
    node.create_timer(0.001, lambda: ran.append("first") or later.cancel())
    later = node.create_timer(0.001, lambda: ran.append("later"))
    time.sleep(0.01)
    assert executor.run_ready(timeout_sec=1.0) == 1
    assert ran == ["first"]


def test_a_shutdown_from_another_thread_ends_a_wait_without_timeout(context, executor):
    outcome = []

    def wait():
        try:
            executor.run_ready(timeout_sec=None)
        except ExternalShutdownException:
            outcome.append("external shutdown")

    waiting = threading.Thread(target=wait)
    waiting.start()
    time.sleep(0.2)
    context.shutdown()
    waiting.join(timeout=10.0)
    assert not waiting.is_alive()
    assert outcome == ["external shutdown"]


def test_the_parameter_services_answer_a_client(context, node, executor):
    node.declare_parameter("force", "none")
    caller = rclpy.create_node("test_lean_executor_caller", context=context)
    executor.add_node(caller)
    client = caller.create_client(SetParameters, "/test_lean_executor/set_parameters")
    assert spin_until(executor, client.service_is_ready)
    future = client.call_async(set_force("td3"))
    assert spin_until(executor, future.done)
    assert future.result().results[0].successful
    assert node.get_parameter("force").value == "td3"
    caller.destroy_node()


def test_an_entity_destroyed_before_its_node_woke_the_executor_is_left_out(node, executor):
    ran = []
    guard = node.create_guard_condition(lambda: ran.append("guard"))
    gone = create_subscription(node, Int32, "/test_lean_executor/gone", ran.append, CYCLE_QOS)   # no event handlers
    executor.run_ready(timeout_sec=0)   # gathers both
    node._subscriptions.remove(gone)    # Node.destroy_subscription from another thread, up to the wake-up it
    gone.destroy()                      # sends last
    guard.trigger()
    assert executor.run_ready(timeout_sec=1.0) == 1
    assert ran == ["guard"]


class _NodeChangedWhileGathered(Node):
    """A node on which another thread makes an entity while the executor reads its last list of entities."""

    change = None

    @property
    def waitables(self):
        if self.change is not None:
            change, self.change = self.change, None
            change()
        return super().waitables


def test_an_entity_made_by_another_thread_while_the_executor_gathers_is_served(context, node, executor):
    node.declare_parameter("force", "none")
    caller = _NodeChangedWhileGathered("test_lean_executor_racing_caller", context=context)
    clients = []
    caller.change = lambda: clients.append(caller.create_client(SetParameters, "/test_lean_executor/set_parameters"))
    executor.add_node(caller)
    executor.run_ready(timeout_sec=0)   # gathers the caller's entities: its client made meanwhile
    client, = clients
    assert spin_until(executor, client.service_is_ready)
    future = client.call_async(set_force("td3"))
    assert spin_until(executor, future.done, timeout_s=5.0)
    caller.destroy_node()


def test_a_stopping_node_drains_what_is_on_its_way_and_ends_once_no_message_comes_though_it_has_timers(
        node, executor, monkeypatch):
    received, ticks = [], []
    node.create_subscription(Int32, "/test_lean_executor/drained", lambda m: received.append(m.data), CYCLE_QOS)
    publisher = node.create_publisher(Int32, "/test_lean_executor/drained", CYCLE_QOS)
    node.create_timer(DRAIN_QUIET_S / 4, lambda: ticks.append(time.monotonic()))   # as the recorder's match check
    assert spin_until(executor, lambda: publisher.get_subscription_count() == 1 and len(ticks) > 0)
    for k in range(20):
        publisher.publish(Int32(data=k))
    ran_per_wait = []   # the callbacks each of the drain's waits ran
    run_ready = executor.run_ready

    def counted_run_ready(**kwargs) -> int:
        ran_per_wait.append(run_ready(**kwargs))
        return ran_per_wait[-1]

    monkeypatch.setattr(executor, "run_ready", counted_run_ready)
    began = time.monotonic()
    _settle(node, executor)   # what run_node does after a stop signal, with drain (the recorder)
    assert received == list(range(20))
    assert [t for t in ticks if t >= began] == []   # no timer ran while it drained,
    assert ran_per_wait[-1] == 0   # so the drain ended on a quiet wait, not at its limit
