"""The node executables of h2df_mabx_bridge (``ros2 run h2df_mabx_bridge NAME``): each takes the stop signals
before it imports its node (:mod:`h2df_common.stop_signals`). ``virtual_mabx``, a plain command or a node, takes
them in :func:`h2df_mabx_bridge.virtual_mabx.main` when it runs as a node."""

from h2df_common.stop_signals import node_executable

bridge_node = node_executable("h2df_mabx_bridge.bridge_node")
