"""The plan of a rig run: which executables, in which roles, with which parameters make the node graph (pure: no
rclpy, no process).

Every run is the same graph; each node has a :class:`Role`, and the roles
say the start order (:data:`START_ORDER`)::

    recorder, live view  ->  agent_<name> (one per agent), selector, reference  ->  the virtual MABX  ->  the source

The source is the plant node (``plant:=gru`` the GRU surrogate,
``plant:=replay`` a recorded bag) or, for ``plant:=mabx``, the MABX bridge, with
a virtual MABX behind it unless a real MABX's address is given. Each node
starts as ``ros2 run`` would, with ``--ros-args -r __node:=NAME --params-file
rig.yaml`` and then what this run chooses as ``-p name:=value`` (which win over
the file); ``rig.launch.py`` starts the same executables with the same file.
:func:`plan_graph` reads the YAML and the reference and picks free UDP ports;
it starts nothing.
"""

from __future__ import annotations

import dataclasses
import enum
import pathlib
import re
from dataclasses import dataclass, field

from ament_index_python.packages import get_package_share_directory
from h2df_agent.reference import note_outside_trained_range, read_bag_reference, read_load_cycle_csv
from h2df_agent.selector import FALLBACK, SelectorConfig
from h2df_mabx_bridge.mabx_server import VirtualMabxConfig
from h2df_common.config import CLI, HELP, OPTION
from h2df_plant.plant_core import BagReplay
from h2df_common.topics import (ACTUATION_TOPIC, CANDIDATE_TOPIC, DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC,
                               MESSAGE_TYPES, REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC)
from h2df_common.yaml12 import read_yaml, read_yaml_file

from h2df_bringup.processes import free_udp_port

PLANTS = ("gru", "replay", "mabx")
CLOCKS = ("lockstep", "realtime")
AGENT_EXECUTABLES = {"mpc": "mpc_node"}
"""The h2df_agent executable of an agent name that is not a policy's (every other name runs ``agent_node``)."""
BENCH = "bench"
"""``RigConfig.reference`` for the bench's own request, forwarded by the MABX bridge (no reference node)."""
PARAMS_FILE_NAME = "rig.yaml"


class Role(enum.Enum):
    """What a node is to the run: it says when the node starts, and what its end means."""

    RECORDER = "recorder"
    """Records every topic; started first, stopped last."""
    VIEWER = "viewer"
    """Serves the graph's topics to Foxglove (``h2df live``); started with the recorder."""
    AGENT = "agent"
    """Answers each engine cycle with a candidate; the run goes on without one that exits."""
    SELECTOR = "selector"
    """Decides the actuation of each cycle."""
    REFERENCE = "reference"
    """Sends the load request of each cycle."""
    SOURCE = "source"
    """Publishes the engine cycles: the plant node, or the MABX bridge."""
    MABX = "mabx"
    """The virtual MABX behind the bridge: it clocks the cycles, from the bridge's first heartbeat on (so it starts
    before the bridge and waits)."""


START_ORDER = ((Role.RECORDER, Role.VIEWER), (Role.AGENT, Role.SELECTOR, Role.REFERENCE), (Role.MABX,), (Role.SOURCE,))
"""The roles of each start stage, in order: a stage starts once the nodes of the stages before are up."""


def shipped_params_file() -> pathlib.Path:
    """The parameter YAML installed with h2df_bringup (``share/h2df_bringup/config/rig.yaml``)."""
    return pathlib.Path(get_package_share_directory("h2df_bringup")) / "config" / PARAMS_FILE_NAME


@dataclass(frozen=True)
class RigConfig:
    """What one rig run is: the plant, the clock, the agents, the reference; the rest comes from the YAML.

    Each field is an option of ``h2df rig run`` and an argument of
    ``rig.launch.py`` (:mod:`h2df_common.config`).
    """

    plant: str = field(default="gru", metadata={HELP: (
        "gru: the GRU surrogate; replay: the engine cycles of a recorded bag (bag); mabx: the MABX bridge, to a "
        "virtual MABX on this computer unless mabx_address names a real one"), CLI: {"choices": PLANTS}})
    clock: str = field(default="lockstep", metadata={HELP: (
        "lockstep: each cycle as soon as the graph answered the one before (as fast as it goes); realtime: one "
        "cycle every 0.08 s, applying whatever actuation arrived"), CLI: {"choices": CLOCKS}})
    cycles: int = field(default=0, metadata={HELP: (
        "engine cycles to run; 0: as many as the reference has (the replayed bag's with plant replay; until "
        "stopped with the bench's reference)")})
    agents: tuple[str, ...] = field(default=SelectorConfig().agents, metadata={HELP: (
        "the agents, one node each (agent_NAME: agent_node, or mpc_node for mpc), in the selector's cascade order"),
        CLI: {"metavar": "AGENT"}})
    remote_agents: tuple[str, ...] = field(default=(), metadata={HELP: (
        "agents whose node runs on another computer (docs/graph.md): the selector expects their candidates, but "
        "no process is started for them here"), CLI: {"metavar": "AGENT"}})
    force: str = field(default="", metadata={HELP: (
        f"force the selector to one agent or to {FALLBACK}; empty: the cascade chooses")})
    reference: str = field(default="", metadata={HELP: (
        f"the load request: generated, a CSV load cycle (column imep_ref_bar), a recorded bag, or {BENCH} (plant "
        "mabx: the bench's request through the bridge); empty: the replayed bag's with plant replay, else "
        "generated")})
    replay_bag: str = field(default="", metadata={HELP: (
        "the bag to replay (plant replay); also its reference unless reference is given"), OPTION: "bag"})
    mabx_address: str = field(default="", metadata={HELP: (
        "a real MABX's IPv4 address (plant mabx); empty: a virtual MABX on this computer")})
    namespace: str = field(default="", metadata={HELP: (
        "the ROS namespace of the whole graph, e.g. /rig1 (its topics then are /rig1/h2df/...), so that several "
        "rigs share a DDS domain; empty: the root namespace")})
    live: bool = field(default=False, metadata={HELP: (
        "serve the graph's topics to Foxglove while it runs (h2df live, node live: 127.0.0.1:8765 unless "
        "live.host and live.port are set; docs/live_view.md)")})
    params_file: str = field(default="", metadata={HELP: (
        "the parameter YAML (ROS 2 params-file format); empty: h2df_bringup's config/rig.yaml")})
    overrides: tuple[str, ...] = field(default=(), metadata={HELP: (
        "NODE.PARAM=VALUE, e.g. selector.deadline_s=0.03, VALUE read as YAML 1.2 (0.03, 1e-4, true, [ppo,td3]), "
        "applied after everything else; repeatable"), OPTION: "set",
        CLI: {"action": "append", "nargs": None, "metavar": "NODE.PARAM=VALUE"}})


@dataclass(frozen=True)
class NodeLaunch:
    """One node of the graph as the runner starts it."""

    name: str
    """Node name: its section of the parameter YAML and its log ``logs/<name>.log``."""
    role: Role
    package: str
    executable: str
    parameters: dict[str, object]
    """What this run sets on the command line, after the YAML (the YAML's other values stay)."""
    subscribes: tuple[str, ...] = ()
    """Topics the node subscribes once it is up (the runner waits for them before it starts the next stage)."""
    publishes: tuple[str, ...] = ()
    """Topics the node publishes once it is up."""
    waits_for_subscribers: bool = False
    """Whether it holds its first engine cycle until ``min_subscribers`` subscriptions matched (the runner and the
    launch file set it; the plant node and the bridge, ``h2df_common.graph.StartGate``)."""
    exits_when_done: bool = False
    """Whether it exits (status 0) once it ran the run's cycles, which ends the run (the plant node, the virtual
    MABX, the bridge to a real MABX)."""


@dataclass(frozen=True)
class GraphPlan:
    """A :class:`RigConfig` resolved: the nodes in start order and what ends the run."""

    config: RigConfig
    run_dir: pathlib.Path
    params_file: pathlib.Path
    nodes: tuple[NodeLaunch, ...]
    """Every node, in start order (:data:`START_ORDER`, then plan order)."""
    file_parameters: dict[str, dict[str, object]]
    """The parameter file's sections, node name -> parameters."""
    cycles: int
    """Engine cycles the run lasts; 0: until stopped."""

    @property
    def stages(self) -> tuple[tuple[NodeLaunch, ...], ...]:
        """The nodes by start stage (:data:`START_ORDER`), stages without a node left out."""
        stages = (tuple(node for node in self.nodes if node.role in roles) for roles in START_ORDER)
        return tuple(stage for stage in stages if stage)

    @property
    def source(self) -> str:
        """The node whose cycles drive the run: the virtual MABX if there is one, else the source (the plant node,
        or the bridge to a real MABX)."""
        return next(node.name for role in (Role.MABX, Role.SOURCE) for node in self.nodes if node.role is role)

    def names(self, *roles: Role) -> tuple[str, ...]:
        """Node names of the nodes in ``roles``, in start order."""
        return tuple(node.name for node in self.nodes if node.role in roles)


def read_params_file(path: pathlib.Path) -> dict[str, dict[str, object]]:
    """Node name -> its ``ros__parameters`` of a ROS 2 params file (YAML 1.2); ``ValueError`` if it is not one.

    A section is named by the node's name alone (``plant``: the node ``/plant``) or with its namespace
    (``/**/plant``: ``plant`` in any namespace, as ``config/rig.yaml`` names them); either is the node ``plant``.
    """
    if not path.is_file():
        raise FileNotFoundError(f"parameter file {path} does not exist")
    content = read_yaml_file(path) or {}
    if not isinstance(content, dict) or not all(
            isinstance(section, dict) and isinstance(section.get("ros__parameters", {}), dict)
            for section in content.values()):
        raise ValueError(f"{path} is not a ROS 2 params file (node_name: {{ros__parameters: {{name: value}}}})")
    return {name.rsplit("/", 1)[-1]: dict(section.get("ros__parameters") or {}) for name, section in content.items()}


def parse_overrides(settings: tuple[str, ...]) -> dict[str, dict[str, object]]:
    """``NODE.PARAM=VALUE`` strings as node -> {param: value}, VALUE read as YAML 1.2 (``0.1``, ``1e-4``, ``true``,
    ``[1, 2]``)."""
    overrides: dict[str, dict[str, object]] = {}
    for setting in settings:
        target, equals, text = setting.partition("=")
        node, dot, parameter = target.partition(".")
        if not (equals and dot and node and parameter):
            raise ValueError(f"--set {setting!r}: write NODE.PARAM=VALUE, e.g. selector.deadline_s=0.03")
        overrides.setdefault(node, {})[parameter] = read_yaml(text, f"--set {setting}")
    return overrides


def as_declared(values: dict[str, object], declared: dict[str, object]) -> dict[str, object]:
    """``values`` with an int given for a parameter ``declared`` (in the YAML or by the run) as a float made a float,
    so that ``--set selector.deadline_s=1`` reaches the node as the double it declares."""
    return {name: float(value) if isinstance(declared.get(name), float) and type(value) is int else value
            for name, value in values.items()}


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
        load_cycle = read_load_cycle_csv(reference)
        note_outside_trained_range(load_cycle)
        length = len(load_cycle)
    else:
        raise FileNotFoundError(f"reference {reference!r} is neither 'generated', '{BENCH}', a CSV file "
                                "(column imep_ref_bar) nor a bag directory")
    return NodeLaunch("reference", Role.REFERENCE, "h2df_bringup", "reference_node", parameters, subscribes,
                      (REFERENCE_TOPIC,)), length


def _source_nodes(config: RigConfig, cycles: int, virtual_mabx_deadline_s: float) -> list[NodeLaunch]:
    """The node(s) that make the engine cycles: the source, and the virtual MABX behind a bridge."""
    if config.plant in ("gru", "replay"):
        parameters: dict[str, object] = {"mode": config.plant, "clock": config.clock, "n_cycles": cycles}
        if config.plant == "replay":
            parameters["bag"] = str(pathlib.Path(config.replay_bag).resolve())
        return [NodeLaunch("plant", Role.SOURCE, "h2df_plant", "plant_node", parameters, (ACTUATION_TOPIC,),
                           (ENGINE_CYCLE_TOPIC,), waits_for_subscribers=True, exits_when_done=True)]
    # The bridge stops after forwarding the run's cycles, and so does a virtual MABX after running them: the bridge
    # ends the run before the MABX falls silent, the virtual MABX also after the bridge was restarted mid-run.
    bridge = NodeLaunch("mabx_bridge", Role.SOURCE, "h2df_mabx_bridge", "bridge_node", {"n_cycles": cycles},
                        (ACTUATION_TOPIC,), (ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC), waits_for_subscribers=True,
                        exits_when_done=cycles > 0)
    if config.mabx_address:
        return [dataclasses.replace(bridge, parameters={**bridge.parameters, "mabx_address": config.mabx_address})]
    mabx_port = free_udp_port()
    bridge_port = free_udp_port()
    while bridge_port == mabx_port:
        bridge_port = free_udp_port()
    bridge_parameters: dict[str, object] = {**bridge.parameters, "mabx_address": "127.0.0.1", "mabx_port": mabx_port,
                                            "local_address": "127.0.0.1", "local_port": bridge_port}
    if config.clock == "lockstep":
        # The virtual MABX waits up to its deadline for each command, so a cycle report that a busy machine
        # delayed by less is not stale: the bridge drops only the ones later than that.
        bridge_parameters["deadline_s"] = virtual_mabx_deadline_s
    # It starts cycling at the bridge's first heartbeat, which the bridge sends once the graph is ready.
    virtual_mabx = NodeLaunch("virtual_mabx", Role.MABX, "h2df_mabx_bridge", "virtual_mabx", {
        "address": "127.0.0.1", "port": mabx_port, "clock": config.clock, "cycles": cycles}, (), (DIAGNOSTICS_TOPIC,),
        exits_when_done=cycles > 0)
    return [dataclasses.replace(bridge, parameters=bridge_parameters), virtual_mabx]


def _check(config: RigConfig) -> None:
    """``ValueError`` that says what to change for a choice that cannot run."""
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
    if config.plant == "replay" and not pathlib.Path(config.replay_bag, "metadata.yaml").is_file():
        raise FileNotFoundError(f"--bag {config.replay_bag}: no rosbag2 bag there (a directory with metadata.yaml, "
                                "such as RUN_DIR/bag of a recorded run)")
    if config.mabx_address and config.plant != "mabx":
        raise ValueError("--mabx-address is the MABX of --plant mabx")
    if config.namespace and not re.fullmatch(r"(/[A-Za-z_][A-Za-z0-9_]*)+", config.namespace):
        raise ValueError(f"namespace {config.namespace!r}: give an absolute ROS namespace such as /rig1 (names of "
                         "letters, digits and _, not starting with a digit)")


def plan_graph(config: RigConfig, run_dir: str | pathlib.Path) -> GraphPlan:
    """The nodes of ``config``'s run into ``run_dir``, in start order, with the parameters this run sets.

    Raises ``ValueError`` (or ``FileNotFoundError``) that says what to change
    for a bad choice, a bad reference or replay bag, or a ``--set`` of a node
    that is not in the graph, before anything is started.
    """
    _check(config)
    params_file = pathlib.Path(config.params_file).resolve() if config.params_file else shipped_params_file()
    yaml_params = read_params_file(params_file)
    overrides = parse_overrides(config.overrides)
    settings = {name: {**yaml_params.get(name, {}), **overrides.get(name, {})} for name in ("reference", "recorder",
                                                                                             "virtual_mabx")}

    reference, reference_cycles = _reference_node(config, settings["reference"])
    if reference is None and not config.mabx_address and not settings["virtual_mabx"].get("load_request_bar"):
        raise ValueError("--reference bench with the virtual MABX needs its request: "
                         "--set virtual_mabx.load_request_bar=<IMEP bar>")
    if config.cycles:
        cycles = config.cycles
    elif config.plant == "replay":
        cycles = len(BagReplay(config.replay_bag))
    else:
        cycles = reference_cycles
    recorder = NodeLaunch("recorder", Role.RECORDER, "h2df_bringup", "recorder_node",
                          {"run_dir": str(pathlib.Path(run_dir).resolve())},
                          tuple(settings["recorder"].get("topics", MESSAGE_TYPES)), (DIAGNOSTICS_TOPIC,))
    agents = [NodeLaunch(f"agent_{agent}", Role.AGENT, "h2df_agent", AGENT_EXECUTABLES.get(agent, "agent_node"),
                         {"agent": agent}, (ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC), (CANDIDATE_TOPIC,))
              for agent in config.agents if agent not in config.remote_agents]
    selector = NodeLaunch("selector", Role.SELECTOR, "h2df_agent", "selector_node",
                          {"agents": list(config.agents), "force": config.force},
                          (ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, CANDIDATE_TOPIC),
                          (ACTUATION_TOPIC, SELECTOR_STATUS_TOPIC))
    deadline_s = float(settings["virtual_mabx"].get("deadline_s", VirtualMabxConfig.deadline_s))
    live = NodeLaunch("live", Role.VIEWER, "h2df_bringup", "live_node", {}, tuple(MESSAGE_TYPES))
    planned = [recorder, *([live] if config.live else []), *agents, selector, *([reference] if reference else []),
               *_source_nodes(config, cycles, deadline_s)]

    names = [node.name for node in planned]
    for name in overrides:
        if name not in names:
            raise ValueError(f"--set {name}.…: there is no node {name!r} in this graph (nodes: {', '.join(names)})")
    nodes = [dataclasses.replace(node, parameters={**node.parameters, **as_declared(
        overrides.get(node.name, {}), {**yaml_params.get(node.name, {}), **node.parameters})}) for node in planned]
    nodes.sort(key=lambda node: next(i for i, roles in enumerate(START_ORDER) if node.role in roles))
    return GraphPlan(config, pathlib.Path(run_dir), params_file, tuple(nodes), yaml_params, cycles)
