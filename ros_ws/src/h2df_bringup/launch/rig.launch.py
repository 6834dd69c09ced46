"""The h2df node graph on a ROS 2 Jazzy install: the same executables and parameter YAML as ``h2df rig run``.

    ros2 launch h2df_bringup rig.launch.py plant:=mabx mabx_address:=192.168.140.2 clock:=realtime
    ros2 launch h2df_bringup rig.launch.py plant:=gru clock:=lockstep cycles:=5000 run_dir:=runs/gru-1

``h2df_bringup.rig.plan_graph`` decides the nodes and what each run sets (as
for ``h2df rig run``); every node gets ``config/rig.yaml`` (or
``params_file:=``) first and those settings after it. Launch starts the nodes
together, not one after the other: the plant node waits for its subscribers
before its first cycle, but with ``plant:=mabx`` a node that comes up late may
miss the first cycles (``h2df rig run`` starts them in order and misses none).
The launch ends when the plant node has run its cycles; with ``plant:=mabx``
it runs until Ctrl-C (the recorder closes the bag on the way out).
"""

import time

from h2df_bringup.rig import BENCH, CLOCKS, PLANTS, RigConfig, plan_graph
from h2df_plant.topics import ENGINE_CYCLE_TOPIC
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

ARGUMENTS = {
    "plant": ("gru", f"the plant: {' | '.join(PLANTS)}"),
    "clock": ("lockstep", f"{' | '.join(CLOCKS)}"),
    "mabx_address": ("", "a real MABX's IPv4 address (plant:=mabx); empty: a virtual MABX on this computer"),
    "cycles": ("0", "engine cycles to run; 0: the reference's length"),
    "agents": ("ppo td3", "the agents, space-separated, in cascade order"),
    "remote_agents": ("", "agents whose agent_node runs on another computer (space-separated): not started here"),
    "force": ("", "force one agent or fallback; empty: the cascade chooses"),
    "reference": ("", f"generated | a CSV load cycle | a recorded bag | {BENCH} (plant:=mabx); "
                      "empty: generated, or with plant:=replay the replayed bag's"),
    "bag": ("", "the bag to replay (plant:=replay)"),
    "params_file": ("", "parameter YAML; empty: h2df_bringup's config/rig.yaml"),
    "run_dir": ("", "the run directory (the bag goes to RUN_DIR/bag/); empty: runs/launch-PLANT-TIME"),
}
"""Launch argument -> (default, description)."""


def launch_setup(context):
    """The graph's nodes for the launch arguments given."""
    argument = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    config = RigConfig(plant=argument["plant"], clock=argument["clock"], cycles=int(argument["cycles"]),
                       agents=tuple(argument["agents"].split()),
                       remote_agents=tuple(argument["remote_agents"].split()), force=argument["force"],
                       reference=argument["reference"], replay_bag=argument["bag"],
                       mabx_address=argument["mabx_address"], params_file=argument["params_file"])
    run_dir = argument["run_dir"] or f"runs/launch-{config.plant}-{time.strftime('%Y%m%d-%H%M%S')}"
    plan = plan_graph(config, run_dir)

    actions = []
    for launch in plan.nodes:
        parameters = dict(launch.parameters)
        if launch.name == "plant":   # its first cycle waits until every other node listens
            parameters.setdefault("min_subscribers", sum(ENGINE_CYCLE_TOPIC in n.subscribes for n in plan.nodes))
        node = Node(package=launch.package, executable=launch.executable, name=launch.name, output="screen",
                    parameters=[str(plan.params_file), parameters])
        actions.append(node)
        if launch.name == "plant":
            actions.append(RegisterEventHandler(OnProcessExit(
                target_action=node, on_exit=[EmitEvent(event=Shutdown(reason="the plant ran its cycles"))])))
    return actions


def generate_launch_description():
    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=default, description=description)
          for name, (default, description) in ARGUMENTS.items()),
        OpaqueFunction(function=launch_setup),
    ])
