"""The graph's publishers and subscriptions go without rclpy's two default QoS-event handlers per endpoint, which
every node's executor would otherwise rebuild into its wait set at each wake-up (docs/graph.md, The executor's
wait): ``h2df_common.graph.create_publisher`` and ``create_subscription`` make them, and every node uses them."""

from __future__ import annotations

import pathlib
import re

import rclpy
from h2df_common.graph import CYCLE_QOS, create_publisher, create_subscription
from h2df_msgs.msg import EngineCycle
from rclpy.event_handler import EventHandler

ROOT = pathlib.Path(__file__).resolve().parent.parent
SOURCES = (ROOT / "ros_ws" / "src", ROOT / "training" / "h2df_training")
HELPERS = ROOT / "ros_ws" / "src" / "h2df_common" / "h2df_common" / "graph.py"


def event_handlers(node) -> int:
    return sum(isinstance(waitable, EventHandler) for waitable in node.waitables)


def test_the_helpers_make_endpoints_without_handlers_and_keep_a_matched_callback():
    rclpy.init()
    try:
        node = rclpy.create_node("test_endpoints")
        own = event_handlers(node)   # rclpy's /parameter_events publisher
        node.create_publisher(EngineCycle, "plain", CYCLE_QOS)
        assert event_handlers(node) == own + 2   # what each endpoint costs by default
        create_publisher(node, EngineCycle, "lean", CYCLE_QOS)
        create_subscription(node, EngineCycle, "lean", lambda message: None, CYCLE_QOS)
        assert event_handlers(node) == own + 2
        create_subscription(node, EngineCycle, "lean", lambda message: None, CYCLE_QOS, raw=True,
                            matched=lambda info: None)
        assert event_handlers(node) == own + 3   # the matched callback's handler only
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_every_node_makes_its_endpoints_with_the_helpers():
    plain = [f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
             for source in SOURCES for path in sorted(source.rglob("*.py")) if path != HELPERS
             for number, line in enumerate(path.read_text().splitlines(), 1)
             if re.search(r"\.create_(publisher|subscription)\(", line)]
    assert plain == [], "make these with h2df_common.graph.create_publisher / create_subscription"
