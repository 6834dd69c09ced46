"""The h2df node graph on a ROS 2 Jazzy install: the same executables, parameter YAML and run directory as
``h2df rig run``.

    ros2 launch h2df_bringup rig.launch.py plant:=mabx mabx_address:=192.168.140.2 clock:=realtime
    ros2 launch h2df_bringup rig.launch.py plant:=gru clock:=lockstep cycles:=5000 run_dir:=runs/gru-1
    ros2 launch h2df_bringup rig.launch.py namespace:=/rig1 live:=true

``h2df_bringup.rig.plan.plan_graph`` decides the nodes and what each run sets
(as for ``h2df rig run``, whose options are these arguments:
``h2df_bringup.rig.plan.RigConfig``); every node gets ``config/rig.yaml`` (or
``params_file:=``) first and those settings after it, all of them in
``namespace`` (pushed as launch's ``ros_namespace``, so an including launch
file's namespace applies too). Launch starts the nodes together; the source
(the plant node, or the bridge, which starts a virtual MABX with its first
heartbeat) holds its first cycle until every other node listens and the
recorder hears every publisher, so no topic misses a cycle. The run directory
is the runner's (``h2df_bringup.rig.record``): ``bag/``, ``logs/<node>.log``
(each node's output, also shown on the screen), ``config.json`` (rewritten
as nodes start and exit) and ``parameters.yaml``, what the run sets on each
node, which the nodes read after the YAML. The launch ends when the node that runs the cycles
(the plant node, the virtual MABX, the bridge to a real MABX) has run them,
when any other node but an agent exits (as ``h2df rig run`` stops; the run
goes on without an agent), or at Ctrl-C; every node then stops cleanly and the
recorder closes the bag. ``ros2 launch`` exits 0 whatever its nodes did, as
launch does; ``config.json`` has each node's exit status. Report the run
afterwards with ``h2df report RUN_DIR``.
"""

import time

from h2df_bringup.rig.plan import RigConfig, Role, plan_graph
from h2df_bringup.rig.record import log_path, make_run_dir, node_entry, write_config, write_parameters
from h2df_common.config import from_texts, launch_arguments
from h2df_common.topics import ENGINE_CYCLE_TOPIC
from launch import LaunchDescription
from launch.actions import (DeclareLaunchArgument, EmitEvent, GroupAction, LogInfo, OpaqueFunction,
                            RegisterEventHandler)
from launch.event_handlers import OnProcessExit, OnProcessIO, OnProcessStart
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node, PushRosNamespace

ARGUMENTS = {**launch_arguments(RigConfig),
             "run_dir": ("", "the run directory (the bag goes to RUN_DIR/bag/); empty: runs/launch-PLANT-TIME")}
"""Launch argument -> (default, description): ``RigConfig``'s options (a list: items separated by spaces), and the
run directory."""
STARTED_BY = "ros2 launch"
"""``started_by`` of a launch's ``config.json``."""


def run_parameters(plan) -> dict[str, dict[str, object]]:
    """Node name -> what this launch sets on it after the parameter file: the plan's settings, and for the source
    the subscribers of the engine cycles its first cycle waits for (every other node that subscribes to them)."""
    subscribers = sum(ENGINE_CYCLE_TOPIC in launch.subscribes for launch in plan.nodes)
    return {launch.name: {**({"min_subscribers": subscribers} if launch.waits_for_subscribers else {}),
                          **launch.parameters} for launch in plan.nodes}


class RunRecord:
    """What the launch keeps in the run directory: each node's output in its log, its command and exit status in
    ``config.json``, and what the run sets on each node in ``parameters.yaml``, which the nodes read."""

    def __init__(self, plan) -> None:
        make_run_dir(plan.run_dir)
        self.plan = plan
        parameters = run_parameters(plan)
        self.parameters_file = write_parameters(plan, parameters)
        self.nodes = {launch.name: node_entry(launch, [], {**plan.file_parameters.get(launch.name, {}),
                                                           **parameters[launch.name]}, None) for launch in plan.nodes}
        self._logs = {launch.name: log_path(plan, launch.name).open("a", buffering=1) for launch in plan.nodes}
        write_config(plan, self.nodes, STARTED_BY)

    def log(self, name: str):
        """The handler of node ``name``'s output: each chunk appended to its log."""
        def on_output(event) -> None:
            self._logs[name].write(event.text.decode(errors="replace"))
        return on_output

    def started(self, name: str):
        """The handler of node ``name``'s start: its command line into ``config.json``."""
        def on_start(event, _context) -> None:
            self.nodes[name]["command"] = list(event.cmd)
            write_config(self.plan, self.nodes, STARTED_BY)
        return on_start

    def exited(self, launch):
        """The handler of node ``launch``'s exit: its status into ``config.json``, its log closed; and the end of the
        run, unless it is an agent or the run is ending already: the node that runs the cycles ran them (status 0),
        or a node the run cannot do without exited."""
        name = launch.name

        def on_exit(event, context):
            self.nodes[name]["exit_status"] = event.returncode
            self._logs[name].close()
            write_config(self.plan, self.nodes, STARTED_BY)
            if context.is_shutdown or launch.role is Role.AGENT:
                return None
            if launch.exits_when_done and event.returncode == 0:
                reason = f"{name} ran its cycles"
            else:
                reason = f"{name} exited with status {event.returncode}; its log: {log_path(self.plan, name)}"
            return [LogInfo(msg=f"the run ends: {reason}"), EmitEvent(event=Shutdown(reason=reason))]
        return on_exit


def launch_setup(context):
    """The graph's nodes for the launch arguments given, in the graph's namespace."""
    argument = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    config = from_texts(RigConfig, argument)
    run_dir = argument["run_dir"] or f"runs/launch-{config.plant}-{time.strftime('%Y%m%d-%H%M%S')}"
    plan = plan_graph(config, run_dir)
    record = RunRecord(plan)

    actions = [PushRosNamespace(config.namespace)] if config.namespace else []
    for launch in plan.nodes:
        node = Node(package=launch.package, executable=launch.executable, name=launch.name, output="screen",
                    parameters=[str(plan.params_file), str(record.parameters_file)])
        actions += [node, *(RegisterEventHandler(handler) for handler in (
            OnProcessIO(target_action=node, on_stdout=record.log(launch.name), on_stderr=record.log(launch.name)),
            OnProcessStart(target_action=node, on_start=record.started(launch.name)),
            OnProcessExit(target_action=node, on_exit=record.exited(launch))))]
    return [GroupAction(actions)]


def generate_launch_description():
    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=default, description=description)
          for name, (default, description) in ARGUMENTS.items()),
        OpaqueFunction(function=launch_setup),
    ])
