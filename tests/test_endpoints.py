"""The graph's publishers and subscriptions go without rclpy's two default QoS-event handlers per endpoint, which
every node's executor would otherwise rebuild into its wait set at each wake-up (docs/graph.md, The executor's
wait): ``h2df_common.graph.create_publisher`` and ``create_subscription`` make them, and every node uses them;
``prepare_to_spin`` (what ``run_node`` does before it spins) takes them off the ``/parameter_events`` publisher
rclpy makes for every node."""

from __future__ import annotations

import pathlib
import re

import rclpy
from h2df_common.graph import CYCLE_QOS, create_publisher, create_subscription, prepare_to_spin
from h2df_msgs.msg import EngineCycle
from rcl_interfaces.msg import ParameterEvent
from rclpy.event_handler import EventHandler
from rclpy.parameter import Parameter

ROOT = pathlib.Path(__file__).resolve().parent.parent
SOURCES = (ROOT / "ros_ws" / "src", ROOT / "training" / "h2df_training")
SETTINGS = 200
"""How often the parameter is set, each followed by up to 0.1 s of listening, before the test gives up."""
HELPERS = ROOT / "ros_ws" / "src" / "h2df_common" / "h2df_common" / "graph.py"


def event_handlers(node) -> int:
    return sum(isinstance(waitable, EventHandler) for waitable in node.waitables)


def test_the_helpers_make_endpoints_without_handlers():
    rclpy.init()
    try:
        node = rclpy.create_node("test_endpoints")
        own = event_handlers(node)   # rclpy's /parameter_events publisher
        node.create_publisher(EngineCycle, "plain", CYCLE_QOS)
        assert event_handlers(node) == own + 2   # what each endpoint costs by default
        create_publisher(node, EngineCycle, "lean", CYCLE_QOS)
        create_subscription(node, EngineCycle, "lean", lambda message: None, CYCLE_QOS)
        create_subscription(node, EngineCycle, "lean", lambda message: None, CYCLE_QOS, raw=True)
        assert event_handlers(node) == own + 2
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_a_node_without_the_parameter_events_handlers_still_publishes_its_parameter_changes():
    rclpy.init()
    try:
        node = rclpy.create_node("test_parameter_events")
        node.declare_parameter("force", "")
        prepare_to_spin(node)
        assert event_handlers(node) == 0
        listener = rclpy.create_node("test_parameter_events_listener")
        heard = []
        create_subscription(listener, ParameterEvent, "/parameter_events", heard.append, 100)
        changed = []
        # /parameter_events is volatile: set the parameter again until the listener is matched and hears a change.
        for attempt in range(1, SETTINGS + 1):
            assert node.set_parameters([Parameter("force", value=f"agent_{attempt}")])[0].successful
            rclpy.spin_once(listener, timeout_sec=0.1)
            changed = [event for event in heard if event.node == "/test_parameter_events" and event.changed_parameters]
            if changed:
                break
        assert changed, f"no parameter change of the node came on /parameter_events after {SETTINGS} settings"
        parameter = changed[0].changed_parameters[0]
        assert parameter.name == "force" and parameter.value.string_value.startswith("agent_")
        listener.destroy_node()
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_every_node_makes_its_endpoints_with_the_helpers():
    plain = [f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
             for source in SOURCES for path in sorted(source.rglob("*.py")) if path != HELPERS
             for number, line in enumerate(path.read_text().splitlines(), 1)
             if re.search(r"\.create_(publisher|subscription)\(", line)]
    assert plain == [], "make these with h2df_common.graph.create_publisher / create_subscription"
