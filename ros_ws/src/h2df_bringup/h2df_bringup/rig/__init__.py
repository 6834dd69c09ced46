"""A rig run, in three rooms: which nodes with which parameters make the graph (:mod:`.plan`, pure), what the
runner sees of the running graph (:mod:`.watch`, its own rclpy node), and the processes (:mod:`.run`).

``plan_graph`` turns a ``RigConfig`` into a ``GraphPlan`` without starting
anything; ``RigRun`` starts the plan's nodes as ``ros2 run`` would, in the
order of their roles, each stage once the ROS graph shows the one before up,
and stops them at the end; ``GraphWatch`` is how it knows.
"""
