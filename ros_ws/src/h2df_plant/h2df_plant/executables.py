"""The node executables of h2df_plant (``ros2 run h2df_plant NAME``): each takes the stop signals
before it imports its node (:mod:`h2df_common.stop_signals`)."""

from h2df_common.stop_signals import node_executable

plant_node = node_executable("h2df_plant.plant_node")
