"""The live view: the graph's topics served to Foxglove over its WebSocket protocol (``foxglove-sdk``), and the
Foxglove layout that shows a live rig and a recorded bag alike (pure: no rclpy).

:class:`LiveServer` serves each topic as a channel under its resolved name (``/h2df/engine_cycle``;
``/rig1/h2df/engine_cycle`` under a namespace), with the messages as the recorder writes them into its bag:
message encoding ``cdr``, the schema named by the ROS type (``h2df_msgs/msg/EngineCycle``) in encoding
``ros2msg`` with its definition (:func:`h2df_common.msgtypes.message_definition`). These are the channels and schemas
of the recorder's MCAP file, so the one layout of :func:`layout` (shipped as ``config/foxglove_layout.json``)
opens both (docs/live_view.md).

The layout shows IMEP and its reference, the four actuators against their bounds, NOx, soot and MPRR against
their hard and soft limits, the active source, and the latencies. Two user scripts in it compute in Foxglove what
the messages do not carry: ``/studio_script/h2df_cycle`` pairs each engine cycle with the load request for that
cycle and carries the bounds and limits of :mod:`h2df_common.signals`; ``/studio_script/h2df_agent_turnaround``
is each candidate's agent turnaround.
"""

from __future__ import annotations

import json
import pathlib

import foxglove
import foxglove.layouts as fl
from h2df_agent.selector import SelectorConfig
from h2df_common import signals
from h2df_common.msgtypes import message_definition
from h2df_common.topics import (CANDIDATE_TOPIC, ENGINE_CYCLE_TOPIC, REFERENCE_TOPIC, SELECTOR_STATUS_TOPIC,
                               resolved)

DEFAULT_HOST = "127.0.0.1"
"""Where the server listens by default: this computer only."""
DEFAULT_PORT = 8765
"""Foxglove's usual WebSocket port."""
LAYOUT_FILE = "foxglove_layout.json"
"""The shipped layout's name in h2df_bringup's ``config/``."""
AGENTS = SelectorConfig().agents
"""The agents whose turnaround the layout plots (the default graph's)."""
CYCLE_SCRIPT_TOPIC = "/studio_script/h2df_cycle"
TURNAROUND_SCRIPT_TOPIC = "/studio_script/h2df_agent_turnaround"


class LiveServer:
    """A Foxglove WebSocket server with one channel per topic (resolved name -> ROS message type)."""

    def __init__(self, topics: dict[str, str], host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> None:
        """Start serving on ``host``:``port`` (0: a free port); ``ValueError`` if it cannot listen there."""
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name="h2df", host=host, port=port, context=self._context)
        except RuntimeError as error:
            raise ValueError(f"cannot serve on {host}:{port} ({error}); choose another host or port") from None
        self._channels = {topic: foxglove.Channel(
            topic, message_encoding="cdr", context=self._context, schema=foxglove.Schema(
                name=msgtype, encoding="ros2msg", data=message_definition(msgtype).encode()))
            for topic, msgtype in topics.items()}

    @property
    def port(self) -> int:
        """The port it listens on."""
        return self._server.port

    def forward(self, topic: str, cdr: bytes, log_time_ns: int) -> None:
        """Send one CDR-serialised message of ``topic`` to every client subscribed to it."""
        self._channels[topic].log(cdr, log_time=log_time_ns)

    def stop(self) -> None:
        """Close every connection and stop listening."""
        self._server.stop()


def _script(name: str, source: str) -> fl.UserScript:
    return fl.UserScript(name=name, source_code=source.strip() + "\n")


def _cycle_script() -> fl.UserScript:
    """Each engine cycle with the load request for that cycle (which the reference node sends ahead of it) and
    every bound and limit as constants."""
    constants = {**{f"{a.field}_lower": a.lower for a in signals.ACTUATORS},
                 **{f"{a.field}_upper": a.upper for a in signals.ACTUATORS},
                 **{f"{o.field}_hard_limit": o.hard_limit for o in signals.OUTPUTS},
                 **{f"{o.field}_soft_limit": o.soft_limit for o in signals.OUTPUTS}}
    engine, reference = resolved(ENGINE_CYCLE_TOPIC), resolved(REFERENCE_TOPIC)
    return _script("h2df cycle: the request of each engine cycle, bounds and limits", f"""
// Pairs each engine cycle with the load request for that cycle and adds the actuator bounds and the
// output limits of h2df_common/signals.py (written by h2df_bringup/live_view.py; edit that, not this).
import {{ Input }} from "./types.ts";

export const inputs = ["{reference}", "{engine}"];
export const output = "{CYCLE_SCRIPT_TOPIC}";

const CONSTANTS = {json.dumps(constants)};
const requests = new Map<number, number>();

type Output = {{ cycle: number; imep_bar: number; imep_ref_bar: number }} & typeof CONSTANTS;

export default function script(event: Input<"{reference}"> | Input<"{engine}">): Output | undefined {{
  if (event.topic === "{reference}") {{
    const request = event.message as {{ cycle: number | bigint; imep_ref_bar: number }};
    requests.set(Number(request.cycle), request.imep_ref_bar);
    return undefined;
  }}
  const engine = event.message as {{ cycle: number | bigint; imep_bar: number }};
  const cycle = Number(engine.cycle);
  const imep_ref_bar = requests.get(cycle) ?? NaN;
  for (const old of requests.keys()) {{
    if (old <= cycle) requests.delete(old);
  }}
  return {{ cycle, imep_bar: engine.imep_bar, imep_ref_bar, ...CONSTANTS }};
}}
""")


def _turnaround_script() -> fl.UserScript:
    """Each candidate's agent turnaround: engine cycle received by the agent to the candidate published."""
    candidates = resolved(CANDIDATE_TOPIC)
    return _script("h2df agent turnaround", f"""
// The agent turnaround of each candidate, header.stamp - received_stamp, in microseconds
// (written by h2df_bringup/live_view.py; edit that, not this).
import {{ Input }} from "./types.ts";

export const inputs = ["{candidates}"];
export const output = "{TURNAROUND_SCRIPT_TOPIC}";

type Stamp = {{ sec: number; nanosec?: number; nsec?: number }};
const ns = (t: Stamp): number => t.sec * 1e9 + (t.nanosec ?? t.nsec ?? 0);

export default function script(event: Input<"{candidates}">): {{ agent: string; turnaround_us: number }} {{
  const candidate = event.message as {{ agent: string; header: {{ stamp: Stamp }}; received_stamp: Stamp }};
  return {{ agent: candidate.agent, turnaround_us: (ns(candidate.header.stamp) - ns(candidate.received_stamp)) / 1e3 }};
}}
""")


def _plot(title: str, series: list[fl.PlotSeries], y_label: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, y_axis_label=y_label, is_synced=True,
                                                          show_legend=True, legend_display="floating"))


def _line(value: str, label: str, color: str, style: str = "solid") -> fl.PlotSeries:
    return fl.PlotSeries(value=value, label=label, color=color, line_style=style, timestamp_method="receiveTime")


def _column(panels: list) -> fl.SplitContainer:
    return fl.SplitContainer(direction="column", items=[fl.SplitItem(content=panel) for panel in panels])


def layout() -> fl.Layout:
    """The h2df Foxglove layout (see the module docstring), for the graph in the root namespace."""
    engine, status = resolved(ENGINE_CYCLE_TOPIC), resolved(SELECTOR_STATUS_TOPIC)
    imep = signals.output("imep")
    # the reference last, so that it is drawn on top of the IMEP trace
    tracking = _plot("IMEP and its reference", [
        _line(f"{engine}.{imep.field}", "IMEP", "#1f77b4"),
        _line(f"{CYCLE_SCRIPT_TOPIC}.imep_ref_bar", "reference", "#000000", "dashed")], f"IMEP [{imep.unit}]")
    actuators = [_plot(f"{a.name} against its bounds", [
        _line(f"{engine}.{a.field}", a.name, "#2ca02c"),
        _line(f"{CYCLE_SCRIPT_TOPIC}.{a.field}_lower", "lower bound", "#999999", "dotted"),
        _line(f"{CYCLE_SCRIPT_TOPIC}.{a.field}_upper", "upper bound", "#999999", "dotted")], f"{a.name} [{a.unit}]")
        for a in signals.ACTUATORS]
    limits = [_plot(f"{o.name} against its limits", [
        _line(f"{engine}.{o.field}", o.name, "#9467bd"),
        _line(f"{CYCLE_SCRIPT_TOPIC}.{o.field}_soft_limit", "soft limit", "#ff7f0e", "dashed"),
        _line(f"{CYCLE_SCRIPT_TOPIC}.{o.field}_hard_limit", "hard limit", "#d62728")], f"{o.name} [{o.unit}]")
        for o in signals.OUTPUTS if o.name != "imep"]
    source = fl.StateTransitionsPanel(title="active source", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value=f"{status}.chosen", label="chosen",
                                         timestamp_method="receiveTime")], is_synced=True))
    latency = _plot("latencies", [
        _line(f"{status}.turnaround_us", "selector turnaround", "#8c564b"),
        _line(f"{status}.loop_latency_us", "loop latency", "#e377c2"),
        *(_line(f'{TURNAROUND_SCRIPT_TOPIC}{{agent=="{agent}"}}.turnaround_us', f"agent {agent} turnaround",
                color, "dashed") for agent, color in zip(AGENTS, ("#17becf", "#bcbd22", "#7f7f7f")))], "latency [us]")
    return fl.Layout(
        content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(proportion=2, content=_column([tracking, *limits])),
            fl.SplitItem(proportion=2, content=_column(actuators)),
            fl.SplitItem(proportion=1, content=_column([source, latency]))]),
        user_scripts={"h2df_cycle": _cycle_script(), "h2df_agent_turnaround": _turnaround_script()})


def layout_json() -> str:
    """:func:`layout` as the JSON file Foxglove imports (indented, one trailing newline)."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


def write_layout(path: str | pathlib.Path) -> None:
    """Write :func:`layout_json` to ``path``."""
    pathlib.Path(path).write_text(layout_json())
