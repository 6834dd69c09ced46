"""The node executables of h2df_agent (``ros2 run h2df_agent NAME``): each takes the stop signals
before it imports its node (:mod:`h2df_common.stop_signals`)."""

from h2df_common.stop_signals import node_executable

agent_node = node_executable("h2df_agent.agent_node")
selector_node = node_executable("h2df_agent.selector_node")
mpc_node = node_executable("h2df_agent.mpc_node")
