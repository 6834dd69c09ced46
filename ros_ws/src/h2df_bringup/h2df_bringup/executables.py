"""The node executables of h2df_bringup (``ros2 run h2df_bringup NAME``): each takes the stop signals
before it imports its node (:mod:`h2df_common.stop_signals`)."""

from h2df_common.stop_signals import node_executable

reference_node = node_executable("h2df_bringup.reference_node")
recorder_node = node_executable("h2df_bringup.recorder_node")
live_node = node_executable("h2df_bringup.live_node")
