"""A rig run: which executables with which parameters make the node graph, and running them as processes.

Every run is the same graph, started in stages, each once the nodes of the
one before are up in the graph with their subscriptions, so that no node
misses the first cycle::

    recorder  ->  agent_<name> (one per agent), selector, reference  ->  the source

The source is the plant node (``plant:=gru`` the GRU surrogate, ``plant:=replay``
a recorded bag) or, for ``plant:=mabx``, the MABX bridge with a virtual MABX
behind it unless a real MABX's address is given. Each node starts as
``ros2 run`` would (:mod:`h2df_bringup.processes`), with
``--ros-args -r __node:=NAME --params-file rig.yaml`` and then what this run
chooses as ``-p name:=value`` (which win over the file); ``rig.launch.py``
starts the same executables with the same file.

:func:`plan_graph` (no process, no ROS: it reads the YAML and the reference
and picks free UDP ports) turns a :class:`RigConfig` into a :class:`GraphPlan`. :class:`RigRun` starts the plan, watches the run from a
small ROS node of its own (nodes and endpoints coming up, their parameters,
engine cycles, decisions), ends it when the source has run its cycles, and
stops the nodes with SIGINT in reverse order, the recorder last. A node that
exits early stops the run (:class:`NodeDied`), except an agent: the selector
goes on with the other candidates or the fallback, and the run goes on too.
For the fault matrix, :meth:`RigRun.kill` kills a node mid-run on purpose (the
run goes on without it) and :meth:`RigRun.restart` starts it again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import pathlib
import signal
import subprocess
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import rclpy
import yaml
from ament_index_python.packages import get_package_share_directory
from diagnostic_msgs.msg import DiagnosticArray
from h2df_agent.reference import read_bag_reference, read_load_cycle_csv
from h2df_agent.selector import FALLBACK
from h2df_mabx_bridge.bridge_node import DIAGNOSTIC_NAME as BRIDGE_DIAGNOSTIC
from h2df_mabx_bridge.mabx_server import VirtualMabxConfig
from h2df_mabx_bridge.virtual_mabx import DIAGNOSTIC_NAME as VIRTUAL_MABX_DIAGNOSTIC
from h2df_msgs.msg import EngineCycle, SelectorStatus
from h2df_plant.bag import bag_message_counts, read_messages
from h2df_plant.diagnostics import values_of
from h2df_plant.graph import CYCLE_QOS
from h2df_plant.plant_core import BagReplay
from h2df_plant.topics import (ACTUATION_TOPIC, CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC,
                               MESSAGE_TYPES, REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC)
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import parameter_value_to_python
from rosbags.rosbag2 import ReaderError
from tqdm import tqdm

from h2df_bringup.processes import find_executable, free_udp_port, ros_args, running, stop
from h2df_bringup.recorder_node import BAG_DIR

PLANTS = ("gru", "replay", "mabx")
CLOCKS = ("lockstep", "realtime")
AGENT_EXECUTABLES = {"mpc": "mpc_node"}
"""The h2df_agent executable of an agent name that is not a policy's (every other name runs ``agent_node``)."""
BENCH = "bench"
"""``RigConfig.reference`` for the bench's own request, forwarded by the MABX bridge (no reference node)."""
PARAMS_FILE_NAME = "rig.yaml"
LOG_DIR = "logs"
CONFIG_FILE = "config.json"
DRAIN_TIMEOUT_S = 5.0
"""Longest wait, after the source's last cycle, for the last decision and for the recorder to write it."""
BACKGROUND_NODES = ("recorder", "reference")
"""With ``--clock realtime``, nodes started at a lower CPU priority (``BACKGROUND_NICE``), a deployment choice: on a
busy computer the agents and the selector, whose turnaround counts, get the cores first; the recorder has a whole
cycle to write and the reference answers two cycles ahead (docs/graph.md, Latency)."""
BACKGROUND_NICE = 10
"""How much lower (``nice -n``) the background nodes run."""
CYCLE_CRITICAL_PRIORITY = 10
"""With ``--clock realtime``, the agents and the selector run under the real-time scheduler (SCHED_FIFO) at this
priority where the runner may set it (root or CAP_SYS_NICE; else at the usual priority, with a warning), another
deployment choice: no other process of the computer preempts them within a cycle (docs/graph.md, Latency)."""


def shipped_params_file() -> pathlib.Path:
    """The parameter YAML installed with h2df_bringup (``share/h2df_bringup/config/rig.yaml``)."""
    return pathlib.Path(get_package_share_directory("h2df_bringup")) / "config" / PARAMS_FILE_NAME


@dataclass(frozen=True)
class RigConfig:
    """What one rig run is: the plant, the clock, the agents, the reference; the rest comes from the YAML."""

    plant: str = "gru"
    """gru: the GRU surrogate; replay: the engine cycles of ``replay_bag``; mabx: the MABX bridge, to a virtual
    MABX on this machine unless ``mabx_address`` names a real one."""
    clock: str = "lockstep"
    """lockstep: each cycle as soon as the graph answered the one before (as fast as it can); realtime: one cycle
    every 0.08 s, applying whatever actuation arrived."""
    cycles: int = 0
    """Engine cycles to run; 0: as many as the reference has (the replayed bag's with ``plant="replay"``; until
    stopped with the bench's reference)."""
    agents: tuple[str, ...] = ("ppo", "td3")
    """The agents, one node each (``agent_<name>``: ``agent_node``, or ``mpc_node`` for ``mpc``), in the selector's
    cascade order."""
    remote_agents: tuple[str, ...] = ()
    """Agents of ``agents`` whose node runs on another computer (see docs/graph.md): the selector expects their
    candidates, but no process is started for them here."""
    force: str = ""
    """Force the selector to one agent or to ``"fallback"``; "" lets the cascade choose."""
    reference: str = ""
    """The load request: ``generated`` (the reference node's generator, the YAML's seed and length), a CSV load
    cycle, a recorded bag directory, or ``bench`` (plant mabx: the bench's request through the bridge); "": the
    replayed bag's with ``plant="replay"``, else generated."""
    replay_bag: str = ""
    """The bag to replay (``plant="replay"``)."""
    mabx_address: str = ""
    """A real MABX's IPv4 address (``plant="mabx"``); "": a virtual MABX on this machine."""
    params_file: str = ""
    """The parameter YAML (ROS 2 params-file format); "": the shipped ``config/rig.yaml``."""
    overrides: tuple[str, ...] = ()
    """``NODE.PARAM=VALUE`` settings (VALUE read as YAML), applied after everything else."""


@dataclass(frozen=True)
class NodeLaunch:
    """One node of the graph as the runner starts it."""

    name: str
    """Node name: its section of the parameter YAML and its log ``logs/<name>.log``."""
    package: str
    executable: str
    parameters: dict[str, object]
    """What this run sets on the command line, after the YAML (the YAML's other values stay)."""
    subscribes: tuple[str, ...] = ()
    """Topics the node subscribes once it is up (the runner waits for them before it starts the next node)."""
    publishes: tuple[str, ...] = ()
    """Topics the node publishes once it is up."""

    def command(self, params_file: pathlib.Path) -> list[str]:
        """The command line that starts the node, as ``ros2 run`` would."""
        return [str(find_executable(self.package, self.executable)),
                *ros_args(self.parameters, params_file, self.name)]


@dataclass(frozen=True)
class GraphPlan:
    """A :class:`RigConfig` resolved: the nodes in start order and what ends the run."""

    config: RigConfig
    run_dir: pathlib.Path
    params_file: pathlib.Path
    stages: tuple[tuple[NodeLaunch, ...], ...]
    """The nodes in start order: the recorder; the agents, the selector and the reference together; then the
    source's node(s) one by one (the bridge, then the virtual MABX). Each stage starts once the nodes of the one
    before are up."""
    file_parameters: dict[str, dict[str, object]]
    """The parameter file's sections, node name -> parameters."""
    source: str
    """The node whose cycles drive the run: ``plant``, ``virtual_mabx``, or ``mabx_bridge`` for a real MABX."""
    cycles: int
    """Engine cycles the run lasts; 0: until stopped."""

    @property
    def nodes(self) -> tuple[NodeLaunch, ...]:
        """Every node, in start order (the source last)."""
        return tuple(node for stage in self.stages for node in stage)

    @property
    def cycle_critical_nodes(self) -> tuple[str, ...]:
        """Node names of the agents started here and the selector: the nodes whose turnaround is a goal."""
        return (*self.agent_nodes, "selector")

    @property
    def agent_nodes(self) -> tuple[str, ...]:
        """Node names of the agents started here (an agent that exits early does not stop the run)."""
        return tuple(f"agent_{agent}" for agent in self.config.agents if agent not in self.config.remote_agents)


def read_params_file(path: pathlib.Path) -> dict[str, dict[str, object]]:
    """Node name -> its ``ros__parameters`` of a ROS 2 params file; ``ValueError`` if it is not one."""
    if not path.is_file():
        raise FileNotFoundError(f"parameter file {path} does not exist")
    content = yaml.safe_load(path.read_text()) or {}
    if not isinstance(content, dict) or not all(
            isinstance(section, dict) and isinstance(section.get("ros__parameters", {}), dict)
            for section in content.values()):
        raise ValueError(f"{path} is not a ROS 2 params file (node_name: {{ros__parameters: {{name: value}}}})")
    return {name: dict(section.get("ros__parameters") or {}) for name, section in content.items()}


def parse_overrides(settings: tuple[str, ...]) -> dict[str, dict[str, object]]:
    """``NODE.PARAM=VALUE`` strings as node -> {param: value}, VALUE read as YAML (``0.1``, ``true``, ``[1, 2]``)."""
    overrides: dict[str, dict[str, object]] = {}
    for setting in settings:
        target, equals, text = setting.partition("=")
        node, dot, parameter = target.partition(".")
        if not (equals and dot and node and parameter):
            raise ValueError(f"--set {setting!r}: write NODE.PARAM=VALUE, e.g. selector.deadline_s=0.03")
        overrides.setdefault(node, {})[parameter] = yaml.safe_load(text)
    return overrides


def _reference_node(config: RigConfig, yaml_params: dict[str, object]) -> tuple[NodeLaunch | None, int]:
    """The reference node for ``config.reference`` (``None`` for the bench's) and the reference's length."""
    reference = config.reference or (config.replay_bag if config.plant == "replay" else "generated")
    if reference == BENCH:
        if config.plant != "mabx":
            raise ValueError("--reference bench is the request the bench sends through the MABX bridge; "
                             "it needs --plant mabx")
        return None, 0
    subscribes = (ENGINE_CYCLE_TOPIC,) if not yaml_params.get("period_s") else ()
    if reference == "generated":
        parameters: dict[str, object] = {"source": "generated"}
        length = int(yaml_params.get("n_cycles", 0))
    elif pathlib.Path(reference, "metadata.yaml").is_file():
        parameters = {"source": "bag", "bag": str(pathlib.Path(reference).resolve())}
        length = len(read_bag_reference(reference))
    elif pathlib.Path(reference).is_file():
        parameters = {"source": "csv", "csv_path": str(pathlib.Path(reference).resolve())}
        length = len(read_load_cycle_csv(reference))
    else:
        raise FileNotFoundError(f"reference {reference!r} is neither 'generated', '{BENCH}', a CSV file "
                                "(column imep_ref_bar) nor a bag directory")
    return NodeLaunch("reference", "h2df_bringup", "reference_node", parameters, subscribes,
                      (REFERENCE_TOPIC,)), length


def _source_nodes(config: RigConfig, cycles: int, virtual_mabx_deadline_s: float) -> list[NodeLaunch]:
    """The node(s) that make the engine cycles, in start order."""
    if config.plant in ("gru", "replay"):
        parameters: dict[str, object] = {"mode": config.plant, "clock": config.clock, "n_cycles": cycles}
        if config.plant == "replay":
            parameters["bag"] = str(pathlib.Path(config.replay_bag).resolve())
        return [NodeLaunch("plant", "h2df_plant", "plant_node", parameters, (ACTUATION_TOPIC,),
                           (ENGINE_CYCLE_TOPIC,))]
    bridge = NodeLaunch("mabx_bridge", "h2df_mabx_bridge", "bridge_node", {}, (ACTUATION_TOPIC,),
                        (ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC))
    if config.mabx_address:
        return [dataclasses.replace(bridge, parameters={"mabx_address": config.mabx_address})]
    mabx_port = free_udp_port()
    bridge_port = free_udp_port()
    while bridge_port == mabx_port:
        bridge_port = free_udp_port()
    bridge_parameters: dict[str, object] = {"mabx_address": "127.0.0.1", "mabx_port": mabx_port,
                                            "local_address": "127.0.0.1", "local_port": bridge_port}
    if config.clock == "lockstep":
        # The virtual MABX waits up to its deadline for each command, so a cycle report that a busy machine
        # delayed by less is not stale: the bridge drops only the ones later than that.
        bridge_parameters["deadline_s"] = virtual_mabx_deadline_s
    bridge = dataclasses.replace(bridge, parameters=bridge_parameters)
    virtual_mabx = NodeLaunch("virtual_mabx", "h2df_mabx_bridge", "virtual_mabx", {
        "address": "127.0.0.1", "port": mabx_port, "host_address": "127.0.0.1", "host_port": bridge_port,
        "clock": config.clock, "cycles": cycles}, (), (DIAGNOSTICS_TOPIC,))
    return [bridge, virtual_mabx]


def plan_graph(config: RigConfig, run_dir: str | pathlib.Path) -> GraphPlan:
    """The nodes of ``config``'s run into ``run_dir``, in start order, with the parameters this run sets.

    Raises ``ValueError`` (or ``FileNotFoundError``) that says what to change
    for a bad choice, a bad reference or replay bag, or a ``--set`` of a node
    that is not in the graph, before anything is started.
    """
    if config.plant not in PLANTS:
        raise ValueError(f"plant {config.plant!r}; use one of {', '.join(PLANTS)}")
    if config.clock not in CLOCKS:
        raise ValueError(f"clock {config.clock!r}; use one of {', '.join(CLOCKS)}")
    if config.cycles < 0:
        raise ValueError(f"cycles={config.cycles}: give a number of cycles, or 0 for the reference's length")
    if not config.agents:
        raise ValueError("name at least one agent; to run the fallback map alone, force it (--force fallback)")
    if len(set(config.agents)) != len(config.agents) or not all(a.isidentifier() for a in config.agents):
        raise ValueError(f"agents {list(config.agents)}: give distinct names of letters, digits and _ (ppo td3)")
    if not set(config.remote_agents) <= set(config.agents):
        raise ValueError(f"remote agents {list(config.remote_agents)}: each must be one of the agents "
                         f"({', '.join(config.agents)})")
    if config.force not in ("", FALLBACK, *config.agents):
        raise ValueError(f"--force {config.force!r}: force one of the agents ({', '.join(config.agents)}) "
                         f"or {FALLBACK}")
    if config.plant == "replay" and not config.replay_bag:
        raise ValueError("--plant replay needs the bag to replay (--bag DIR)")
    if config.mabx_address and config.plant != "mabx":
        raise ValueError("--mabx-address is the MABX of --plant mabx")
    params_file = pathlib.Path(config.params_file).resolve() if config.params_file else shipped_params_file()
    yaml_params = read_params_file(params_file)
    overrides = parse_overrides(config.overrides)

    reference, reference_cycles = _reference_node(config, {**yaml_params.get("reference", {}),
                                                           **overrides.get("reference", {})})
    virtual_mabx = {**yaml_params.get("virtual_mabx", {}), **overrides.get("virtual_mabx", {})}
    if reference is None and not config.mabx_address and not virtual_mabx.get("load_request_bar"):
        raise ValueError("--reference bench with the virtual MABX needs its request: "
                         "--set virtual_mabx.load_request_bar=<IMEP bar>")
    if config.cycles:
        cycles = config.cycles
    elif config.plant == "replay":
        cycles = len(BagReplay(config.replay_bag))
    else:
        cycles = reference_cycles
    recorder_topics = {**yaml_params.get("recorder", {}), **overrides.get("recorder", {})}.get(
        "topics", list(MESSAGE_TYPES))
    recorder = NodeLaunch("recorder", "h2df_bringup", "recorder_node",
                          {"run_dir": str(pathlib.Path(run_dir).resolve())}, tuple(recorder_topics))
    loop = [NodeLaunch(f"agent_{agent}", "h2df_agent", AGENT_EXECUTABLES.get(agent, "agent_node"), {"agent": agent},
                       (ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC), (CANDIDATE_TOPIC,))
            for agent in config.agents if agent not in config.remote_agents]
    loop.append(NodeLaunch("selector", "h2df_agent", "selector_node",
                           {"agents": list(config.agents), "force": config.force},
                           (ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, CANDIDATE_TOPIC),
                           (ACTUATION_TOPIC, SELECTOR_STATUS_TOPIC)))
    if reference is not None:
        loop.append(reference)
    source_nodes = _source_nodes(config, cycles, float(virtual_mabx.get("deadline_s", VirtualMabxConfig.deadline_s)))
    stages = [(recorder,), tuple(loop), *((node,) for node in source_nodes)]

    names = [node.name for stage in stages for node in stage]
    for name in overrides:
        if name not in names:
            raise ValueError(f"--set {name}.…: there is no node {name!r} in this graph (nodes: {', '.join(names)})")
    stages = [tuple(dataclasses.replace(node, parameters={**node.parameters, **overrides.get(node.name, {})})
                    for node in stage) for stage in stages]
    source = "plant" if config.plant != "mabx" else ("mabx_bridge" if config.mabx_address else "virtual_mabx")
    return GraphPlan(config, pathlib.Path(run_dir), params_file, tuple(stages), yaml_params, source, cycles)


class NodeDied(RuntimeError):
    """A node of the graph exited before the end of the run; the message names it and its log."""


class GraphWatch:
    """The runner's own ROS node: what it sees of the graph (nodes, endpoints, parameters) and of the run.

    Its callbacks run in a thread of their own, so that it keeps up with a
    lockstep run at full speed whatever the runner does meanwhile.
    """

    def __init__(self, context: Context) -> None:
        self.node = rclpy.create_node("h2df_rig", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, name="h2df_rig_watch", daemon=True)
        self._thread.start()
        self.cycles_seen = 0
        """Engine cycles received (the progress of the run)."""
        self.last_cycle: int | None = None
        """The newest engine cycle's number."""
        self.last_answered: int | None = None
        """The newest engine cycle the selector answered (``SelectorStatus.answers_cycle``)."""
        self.statuses_seen = 0
        """Selector decisions received."""
        self.chosen: Counter[str] = Counter()
        """Selector decisions received per chosen source (an agent's name, ``fallback``, ``hold``)."""
        self.first_cycle_s: float | None = None
        """When the first engine cycle arrived (monotonic clock)."""
        self.last_cycle_s = 0.0
        """When the newest engine cycle arrived (monotonic clock)."""
        self.virtual_mabx_finished = False
        """The virtual MABX said on /diagnostics that it ran its cycles."""
        self.listening = False
        """Whether it subscribes to the run's topics yet (:meth:`listen`)."""

    def listen(self) -> None:
        """Subscribe to the engine cycles, the selector's decisions and /diagnostics."""
        self.node.create_subscription(EngineCycle, ENGINE_CYCLE_TOPIC, self._on_cycle, CYCLE_QOS)
        self.node.create_subscription(SelectorStatus, SELECTOR_STATUS_TOPIC, self._on_status, CYCLE_QOS)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, 10)
        self.listening = True

    def _on_cycle(self, cycle: EngineCycle) -> None:
        self.last_cycle_s = time.monotonic()
        if self.first_cycle_s is None:
            self.first_cycle_s = self.last_cycle_s
        self.cycles_seen += 1
        self.last_cycle = cycle.cycle if self.last_cycle is None else max(self.last_cycle, cycle.cycle)

    def _on_status(self, status: SelectorStatus) -> None:
        self.statuses_seen += 1
        self.chosen[status.chosen] += 1
        self.last_answered = status.answers_cycle if self.last_answered is None else max(
            self.last_answered, status.answers_cycle)

    def _on_diagnostics(self, array: DiagnosticArray) -> None:
        if array.status and array.status[0].name == VIRTUAL_MABX_DIAGNOSTIC:
            self.virtual_mabx_finished = values_of(array).get("finished") == "True"

    def is_up(self, launch: NodeLaunch, stale: frozenset[tuple[int, ...]] = frozenset()) -> bool:
        """Whether ``launch``'s node is in the graph with every subscription and publisher it makes.

        Endpoints whose GID is in ``stale`` (:meth:`endpoint_gids` of a killed
        process, which DDS lists for a while after its death) do not count.
        """
        if launch.name not in self.node.get_node_names():
            return False
        return (all(self._has_endpoint(self.node.get_subscriptions_info_by_topic(t), launch.name, stale)
                    for t in launch.subscribes)
                and all(self._has_endpoint(self.node.get_publishers_info_by_topic(t), launch.name, stale)
                        for t in launch.publishes))

    @staticmethod
    def _has_endpoint(infos, name: str, stale: frozenset[tuple[int, ...]]) -> bool:
        return any(info.node_name == name and tuple(info.endpoint_gid) not in stale for info in infos)

    def endpoint_gids(self, launch: NodeLaunch) -> frozenset[tuple[int, ...]]:
        """The GIDs of the endpoints that node ``launch.name`` has in the graph now on its topics."""
        infos = [*(i for t in launch.subscribes for i in self.node.get_subscriptions_info_by_topic(t)),
                 *(i for t in launch.publishes for i in self.node.get_publishers_info_by_topic(t))]
        return frozenset(tuple(info.endpoint_gid) for info in infos if info.node_name == launch.name)

    def subscriber_count(self, topic: str) -> int:
        """Subscriptions of ``topic`` in the graph, this node's own included."""
        return self.node.count_subscribers(topic)

    def parameters(self, name: str, timeout_s: float = 10.0) -> dict[str, object]:
        """Every parameter of node ``name`` with its value now, asked through its parameter services."""
        listing = self._call(ListParameters, f"/{name}/list_parameters", ListParameters.Request(), timeout_s)
        names = sorted(listing.result.names)
        values = self._call(GetParameters, f"/{name}/get_parameters", GetParameters.Request(names=names), timeout_s)
        return {n: parameter_value_to_python(v) for n, v in zip(names, values.values)}

    def _call(self, service_type, service: str, request, timeout_s: float):
        client = self.node.create_client(service_type, service)
        try:
            answered = threading.Event()
            if client.wait_for_service(timeout_sec=timeout_s):
                future = client.call_async(request)
                future.add_done_callback(lambda _: answered.set())
                if answered.wait(timeout_s) and future.result() is not None:
                    return future.result()
            raise TimeoutError(f"{service} did not answer within {timeout_s} s")
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        """Stop the callback thread and destroy the node."""
        self.executor.shutdown()
        self._thread.join()
        self.node.destroy_node()


@dataclass
class NodeRecord:
    """What the run knows about one started node."""

    launch: NodeLaunch
    command: list[str]
    process: subprocess.Popen
    log: pathlib.Path
    parameters: dict[str, object] = field(default_factory=dict)
    """Its parameters as the node reported them once it was up."""
    died_at_cycle: int | None = None
    """The newest engine cycle when it exited early (-1: before the first; None: it did not)."""
    killed: bool = False
    """Whether its process was killed on purpose (:meth:`RigRun.kill`) and not restarted since."""
    kills: list[dict] = field(default_factory=list)
    """Each kill on purpose: the newest engine cycle then (``at_cycle``), when (``time_ns``, wall clock), the
    ``signal``, the process's ``exit_status`` and its ``log``."""


class RigRun:
    """One run of a :class:`GraphPlan`: ``with RigRun(plan) as run: run.wait()``.

    Entering starts the nodes stage by stage (:attr:`GraphPlan.stages`), each
    stage once the one before is up, so that no node misses the first cycle.
    :meth:`wait` runs until the source has run its cycles. Leaving stops the
    nodes with SIGINT in reverse order, the recorder last, and writes
    ``config.json`` (the run, and every node's command, parameters and exit
    status) beside the bag, also when the run failed.
    """

    def __init__(self, plan: GraphPlan, start_timeout_s: float = 60.0, stall_timeout_s: float = 30.0) -> None:
        self.plan = plan
        self.start_timeout_s = start_timeout_s
        """Longest wait for a node to come up."""
        self.stall_timeout_s = stall_timeout_s
        """Longest the run waits for the next engine cycle before it gives up."""
        self.nodes: dict[str, NodeRecord] = {}
        """The started nodes by name, in start order."""
        self._stack = contextlib.ExitStack()
        self._context = Context()
        self._watch: GraphWatch | None = None
        self._source_finished = False

    @property
    def seconds(self) -> float:
        """Time from the first engine cycle this runner received to the last one."""
        watch = self.watch
        return 0.0 if watch.first_cycle_s is None else watch.last_cycle_s - watch.first_cycle_s

    @property
    def watch(self) -> GraphWatch:
        """The runner's view of the graph (progress, parameters)."""
        assert self._watch is not None, "enter the run first"
        return self._watch

    def process(self, name: str) -> subprocess.Popen:
        """The process of node ``name``."""
        return self.nodes[name].process

    @property
    def deaths(self) -> dict[str, int]:
        """Nodes that exited early -> the newest engine cycle when they did."""
        return {name: record.died_at_cycle for name, record in self.nodes.items()
                if record.died_at_cycle is not None}

    def __enter__(self) -> RigRun:
        run_dir = self.plan.run_dir
        if run_dir.exists():
            raise FileExistsError(f"{run_dir} exists; a run never overwrites another: choose another --out")
        (run_dir / LOG_DIR).mkdir(parents=True)
        rclpy.init(context=self._context)
        self._watch = GraphWatch(self._context)
        try:
            for stage in self.plan.stages:
                names = [launch.name for launch in stage]
                if "mabx_bridge" in names:
                    self.watch.listen()   # before the first cycle comes
                self._wait_up([self._spawn(launch) for launch in stage])
                if "plant" in names:
                    self.watch.listen()   # the plant waits for this subscriber, the last one, to start cycling
                if "mabx_bridge" in names and self.plan.source == "virtual_mabx":
                    self._wait_recorder_hears(BRIDGE_DIAGNOSTIC)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def kill(self, name: str, kill_signal: int = signal.SIGKILL, timeout_s: float = 10.0) -> int:
        """Kill node ``name`` now with ``kill_signal`` (SIGKILL: a crash) and wait until it has exited; its status.

        The fault matrix's hook: the run goes on without the node, which counts
        as killed, not as died (:meth:`wait` does not stop, whichever node it
        is); :meth:`restart` starts it again. ``config.json`` lists the kill
        under the node's ``kills``.
        """
        record = self.nodes[name]
        killed_ns = time.time_ns()
        record.process.send_signal(kill_signal)
        status = record.process.wait(timeout_s)
        record.killed = True
        record.kills.append({"at_cycle": self.watch.last_cycle, "time_ns": killed_ns,
                             "signal": signal.Signals(kill_signal).name, "exit_status": status,
                             "log": str(record.log)})
        return status

    def restart(self, name: str, parameters: dict[str, object] | None = None) -> None:
        """Start node ``name`` again after :meth:`kill`, as before but with ``parameters`` changed (``{"fault": ""}``
        clears an agent's fault); return once it is up, its output in ``logs/<name>.<kills>.log``.

        Up means its own endpoints in the graph: those of the killed process,
        which DDS lists for some 20 s after a SIGKILL, do not count.
        """
        record = self.nodes[name]
        if not record.killed:
            raise ValueError(f"{name} is running: kill it first (RigRun.kill)")
        stale = self.watch.endpoint_gids(record.launch)
        launch = dataclasses.replace(record.launch, parameters={**record.launch.parameters, **(parameters or {})})
        self._wait_up([self._spawn(launch, f"{name}.{len(record.kills)}")], stale)

    def _spawn(self, launch: NodeLaunch, log_name: str | None = None) -> NodeRecord:
        """Start ``launch``'s process, its output into ``logs/<log_name or name>.log``."""
        if launch.name == "plant":
            # It starts cycling once every node before it and this runner subscribe; the runner subscribes once
            # it has the plant's parameters, so that even a short run is asked for them before it ends.
            launch = dataclasses.replace(launch, parameters={
                "min_subscribers": self.watch.subscriber_count(ENGINE_CYCLE_TOPIC) + 1, **launch.parameters})
        command = launch.command(self.plan.params_file)
        log = self.plan.run_dir / LOG_DIR / f"{log_name or launch.name}.log"
        realtime = self.plan.config.clock == "realtime"   # in lockstep every node must keep pace alike
        nice = BACKGROUND_NICE if realtime and launch.name in BACKGROUND_NODES else 0
        critical = realtime and launch.name in self.plan.cycle_critical_nodes
        process = self._stack.enter_context(running(command, log, nice, CYCLE_CRITICAL_PRIORITY if critical else 0))
        earlier = self.nodes.get(launch.name)
        record = self.nodes[launch.name] = NodeRecord(launch, command, process, log,
                                                      kills=earlier.kills if earlier else [])
        return record

    def _wait_up(self, records: list[NodeRecord], stale: frozenset[tuple[int, ...]] = frozenset()) -> None:
        """Wait until the nodes are in the graph with their endpoints (not those in ``stale``, see
        :meth:`GraphWatch.is_up`); read their parameters, check the given ones."""
        deadline = time.monotonic() + self.start_timeout_s
        waiting = list(records)
        while waiting:
            for record in waiting:
                if record.process.poll() is not None:
                    raise NodeDied(f"{record.launch.name} exited with status {record.process.returncode} while "
                                   f"starting; its log: {record.log}\n{_tail(record.log)}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{', '.join(r.launch.name for r in waiting)} did not come up within "
                                   f"{self.start_timeout_s} s; see {self.plan.run_dir / LOG_DIR}")
            waiting = [record for record in waiting if not self.watch.is_up(record.launch, stale)]
            time.sleep(0.02)
        for record in records:
            record.parameters = self.watch.parameters(record.launch.name)
            given = set(record.launch.parameters) | set(self.plan.file_parameters.get(record.launch.name, {}))
            unknown = sorted(given - set(record.parameters))
            if unknown:
                raise ValueError(f"{record.launch.name} has no parameter {', '.join(unknown)} (check --set and "
                                 f"{self.plan.params_file}); its parameters: {', '.join(sorted(record.parameters))}")

    def _wait_recorder_hears(self, diagnostic_name: str) -> None:
        """Wait until the recorder's bag holds a /diagnostics status named ``diagnostic_name``.

        The bridge, unlike the plant node, cannot wait for its subscribers: this
        is the proof that the recorder hears it before the virtual MABX starts
        cycling (the bag is readable while it is written, flushed twice a second).
        """
        recorder = next(node for node in self.plan.nodes if node.name == "recorder")
        if DIAGNOSTICS_TOPIC not in recorder.subscribes:
            return
        bag = self.plan.run_dir / BAG_DIR
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            try:
                if any(array.status and array.status[0].name == diagnostic_name
                       for _, _, array in read_messages(bag, [DIAGNOSTICS_TOPIC])):
                    return
            except (ValueError, FileNotFoundError, ReaderError):   # caught inside a flush; read again
                pass
            time.sleep(0.2)
        raise TimeoutError(f"the recorder did not receive the bridge's /diagnostics within {self.start_timeout_s} s; "
                           f"see {self.plan.run_dir / LOG_DIR}")

    def wait(self, until_cycle: int | None = None, progress: bool = True) -> None:
        """Run until the source has run its cycles (or until engine cycle ``until_cycle`` has passed).

        Raises :class:`NodeDied` when a node other than an agent exits early
        and ``TimeoutError`` when no engine cycle came for ``stall_timeout_s``.
        """
        watch = self.watch
        last_count, last_progress_s = watch.cycles_seen, time.monotonic()
        with tqdm(total=self.plan.cycles or None, initial=watch.cycles_seen, unit="cycle", desc="rig",
                  disable=not progress, leave=False, mininterval=0.5) as bar:
            while not self._source_finished:
                time.sleep(0.05)
                bar.update(watch.cycles_seen - bar.n)
                self._check_processes(bar)
                if watch.cycles_seen != last_count:
                    last_count, last_progress_s = watch.cycles_seen, time.monotonic()
                elif not self._source_finished and time.monotonic() - last_progress_s > self.stall_timeout_s:
                    raise TimeoutError(f"no engine cycle for {self.stall_timeout_s} s after cycle {watch.last_cycle}; "
                                       f"see the logs in {self.plan.run_dir / LOG_DIR}")
                if self._source_done():
                    self._finish()
                if until_cycle is not None and (watch.last_cycle or 0) >= until_cycle:
                    return

    def _check_processes(self, bar: tqdm) -> None:
        for name, record in self.nodes.items():
            status = record.process.poll()
            if status is None or record.died_at_cycle is not None or record.killed:
                continue
            if name == self.plan.source and status == 0:
                self._finish()
                continue
            record.died_at_cycle = self.watch.last_cycle if self.watch.last_cycle is not None else -1
            where = f"{name} exited with status {status} at cycle {self.watch.last_cycle}; its log: {record.log}"
            if name not in self.plan.agent_nodes:
                raise NodeDied(where)
            bar.write(f"warning: {where}; the selector goes on without it")

    def _source_done(self) -> bool:
        """Whether the source has run its cycles (the plant node exits by itself, see _check_processes)."""
        watch, cycles = self.watch, self.plan.cycles
        if self.plan.source == "virtual_mabx":
            return watch.virtual_mabx_finished or (cycles > 0 and (watch.last_cycle or 0) >= cycles - 1)
        return self.plan.source == "mabx_bridge" and cycles > 0 and watch.cycles_seen >= cycles

    def _finish(self) -> None:
        """The source is done: wait for the selector's answer to the last cycle and for the recorder to have
        written what this runner saw (its bag's counts, flushed at least once a second), then let wait() return."""
        if self._source_finished:
            return
        watch = self.watch
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        while (watch.last_cycle is not None and (watch.last_answered or -1) < watch.last_cycle
               and time.monotonic() < deadline):
            time.sleep(0.02)
        while not self._recorded_all_seen() and time.monotonic() < deadline:
            time.sleep(0.1)
        self._source_finished = True

    def _recorded_all_seen(self) -> bool:
        """Whether the bag holds as many engine cycles and decisions as this runner received."""
        if self.nodes["recorder"].killed:
            return True   # it writes nothing more
        seen = {ENGINE_CYCLE_TOPIC: self.watch.cycles_seen, SELECTOR_STATUS_TOPIC: self.watch.statuses_seen}
        try:
            recorded = bag_message_counts(self.plan.run_dir / BAG_DIR)
        except FileNotFoundError:
            return False
        return all(recorded.get(topic, 0) >= count for topic, count in seen.items() if topic in recorded)

    def __exit__(self, *exc_info) -> None:
        try:
            with self._stack:   # then the logs (and every process, should stopping them be interrupted)
                # SIGINT to each node, the last started first, the recorder last; a restarted node in its place
                # (stopped first, it would still be busy with the others' messages when rclpy shuts down under it)
                for record in reversed(self.nodes.values()):
                    stop(record.process)
        finally:
            self._write_config()
            if self._watch is not None:
                self._watch.close()
            rclpy.try_shutdown(context=self._context)

    def _write_config(self) -> None:
        config = {"rig": dataclasses.asdict(self.plan.config), "cycles": self.plan.cycles,
                  "params_file": str(self.plan.params_file), "source": self.plan.source,
                  "nodes": {name: {"package": r.launch.package, "executable": r.launch.executable,
                                   "command": r.command, "parameters": r.parameters,
                                   "exit_status": r.process.returncode, "died_at_cycle": r.died_at_cycle,
                                   "killed": r.killed, "kills": r.kills}
                            for name, r in self.nodes.items()}}
        (self.plan.run_dir / CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n")


def _tail(log: pathlib.Path, lines: int = 5) -> str:
    """The last ``lines`` lines of a log, indented."""
    text = log.read_text(errors="replace").strip().splitlines() if log.is_file() else []
    return "\n".join("    " + line for line in text[-lines:])
