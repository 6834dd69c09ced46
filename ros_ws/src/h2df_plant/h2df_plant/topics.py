"""Topic names of the h2df graph, the message type each carries, and where a run directory keeps them (pure: no
rclpy).

Nodes, the recorder, bag readers and reports take names from here.
"""

BAG_DIR = "bag"
"""The bag's directory inside a run directory (the recorder writes it, reports read it)."""

ENGINE_CYCLE_TOPIC = "/h2df/engine_cycle"
ACTUATION_TOPIC = "/h2df/actuation"
REFERENCE_TOPIC = "/h2df/reference"
CANDIDATE_TOPIC = "/h2df/candidates"
SELECTOR_STATUS_TOPIC = "/h2df/selector_status"
DIAGNOSTICS_TOPIC = "/diagnostics"

MESSAGE_TYPES = {
    ENGINE_CYCLE_TOPIC: "h2df_msgs/msg/EngineCycle",
    ACTUATION_TOPIC: "h2df_msgs/msg/Actuation",
    REFERENCE_TOPIC: "h2df_msgs/msg/LoadReference",
    CANDIDATE_TOPIC: "h2df_msgs/msg/PolicyAction",
    SELECTOR_STATUS_TOPIC: "h2df_msgs/msg/SelectorStatus",
    DIAGNOSTICS_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
}
"""Topic -> ROS message type name, as written into bags."""
