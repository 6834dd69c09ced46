"""The live node: the running graph's topics served to Foxglove over its WebSocket protocol (``h2df live``).

``ros2 run h2df_bringup live_node`` (node name ``live``) with parameters:

- ``host``, ``port``: where the WebSocket server listens (``127.0.0.1``: this computer only; ``0.0.0.0`` for
  every interface; port 0: a free one, named in the log).
- ``topics``: the topics to serve (relative names of ``h2df_common.topics.MESSAGE_TYPES``, resolved in the node's
  namespace; default: all of them).

Each message is passed on as it arrived, serialised (``raw=True``, never deserialised), on a channel named,
encoded and typed as in the recorder's bag (:class:`h2df_bringup.live_view.LiveServer`); the subscriptions have
the recorder's QoS, so a client that keeps up gets every message. Open it in Foxglove with ``ws://HOST:PORT``
and the layout ``config/foxglove_layout.json`` (docs/live_view.md). A port that cannot be bound or a bad
parameter is reported in one line and the node exits with status 2.
"""

from __future__ import annotations

from h2df_common.graph import check_parameters, create_subscription, declare_parameter, run_node
from h2df_common.topics import MESSAGE_TYPES, topic_types
from rclpy.node import Node

from h2df_bringup.live_view import DEFAULT_HOST, DEFAULT_PORT, LiveServer
from h2df_bringup.recorder_node import RECORDER_QOS, ros_message_type


class LiveNode(Node):
    """Subscribes to the topics and forwards each message to the Foxglove server."""

    def __init__(self) -> None:
        super().__init__("live")
        host = declare_parameter(self, "host", DEFAULT_HOST, "address to serve on (127.0.0.1: this computer only)")
        port = declare_parameter(self, "port", DEFAULT_PORT, "WebSocket port (0: a free one)", bounds=(0, 65535))
        topics = declare_parameter(self, "topics", list(MESSAGE_TYPES), "topics to serve, relative names")
        check_parameters(self)
        names = {self.resolve_topic_name(topic): msgtype for topic, msgtype in topic_types(topics).items()}
        self._server = LiveServer(names, host, port)
        for name, msgtype in names.items():
            create_subscription(self, ros_message_type(msgtype), name, lambda cdr, name=name: self._forward(name, cdr),
                                RECORDER_QOS, raw=True)
        self.get_logger().info(f"serving {len(names)} topics to Foxglove on ws://{host}:{self._server.port}")

    def _forward(self, topic: str, cdr: bytes) -> None:
        self._server.forward(topic, cdr, self.get_clock().now().nanoseconds)

    def stop_server(self) -> None:
        """Stop the server: its clients' connections closed; the last thing the node does."""
        self._server.stop()


def main(args: list[str] | None = None) -> None:
    run_node(LiveNode, args, release=LiveNode.stop_server)


if __name__ == "__main__":
    main()
