"""The h2df node graph on a ROS 2 Jazzy install: the same executables and parameter YAML as ``h2df rig run``.

    ros2 launch h2df_bringup rig.launch.py plant:=mabx mabx_address:=192.168.140.2 clock:=realtime
    ros2 launch h2df_bringup rig.launch.py plant:=gru clock:=lockstep cycles:=5000 run_dir:=runs/gru-1

``h2df_bringup.rig.plan.plan_graph`` decides the nodes and what each run sets
(as for ``h2df rig run``, whose options are these arguments:
``h2df_bringup.rig.plan.RigConfig``); every node gets ``config/rig.yaml`` (or
``params_file:=``) first and those settings after it. Launch starts the nodes
together, not one after the other: the plant node waits for its subscribers
before its first cycle, but with ``plant:=mabx`` a node that comes up late may
miss the first cycles (``h2df rig run`` starts them in order and misses none).
The launch ends when the plant node has run its cycles; with ``plant:=mabx``
it runs until Ctrl-C (the recorder closes the bag on the way out).
"""

import time

from h2df_bringup.rig.plan import RigConfig, plan_graph
from h2df_plant.config import from_texts, launch_arguments
from h2df_plant.topics import ENGINE_CYCLE_TOPIC
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

ARGUMENTS = {**launch_arguments(RigConfig),
             "run_dir": ("", "the run directory (the bag goes to RUN_DIR/bag/); empty: runs/launch-PLANT-TIME")}
"""Launch argument -> (default, description): ``RigConfig``'s options (a list: items separated by spaces), and the
run directory."""


def launch_setup(context):
    """The graph's nodes for the launch arguments given."""
    argument = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    config = from_texts(RigConfig, argument)
    run_dir = argument["run_dir"] or f"runs/launch-{config.plant}-{time.strftime('%Y%m%d-%H%M%S')}"
    plan = plan_graph(config, run_dir)

    actions = []
    for launch in plan.nodes:
        parameters = dict(launch.parameters)
        if launch.waits_for_subscribers:   # its first cycle waits until every other node listens
            parameters.setdefault("min_subscribers", sum(ENGINE_CYCLE_TOPIC in n.subscribes for n in plan.nodes))
        node = Node(package=launch.package, executable=launch.executable, name=launch.name, output="screen",
                    parameters=[str(plan.params_file), parameters])
        actions.append(node)
        if launch.exits_when_done:
            actions.append(RegisterEventHandler(OnProcessExit(
                target_action=node, on_exit=[EmitEvent(event=Shutdown(reason=f"{launch.name} ran its cycles"))])))
    return actions


def generate_launch_description():
    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=default, description=description)
          for name, (default, description) in ARGUMENTS.items()),
        OpaqueFunction(function=launch_setup),
    ])
