"""The virtual MABX's server core (pure: no rclpy): the virtual engine behind the MABX UDP protocol.

Like the engine controller on the bench, it runs one engine cycle at a time.
For each cycle it applies the host's :class:`~h2df_mabx_bridge.codec.ActuationCommand`
for that cycle if one arrived in time, else its base calibration
(``signals.BASE_CALIBRATION``, which the engine also starts from), clipped to
the actuator bounds; then it
sends the cycle's :class:`~h2df_mabx_bridge.codec.CycleReport` through the
fault injector. Two clocks:

- ``realtime``: cycle k runs at ``k * signals.CYCLE_TIME_S`` after the first;
  a command for cycle k must have arrived by then.
- ``lockstep``: cycle k+1 runs as soon as the command for it arrived, or
  ``deadline_s`` after cycle k, whichever is first.

Cycling starts once it knows where to send reports: ``host_address`` and
``host_port``, or (by default) the sender of the first valid datagram from
a host, such as the bridge's heartbeat. ``virtual_mabx.py`` runs it as a
plain command or a ROS node.
"""

from __future__ import annotations

import dataclasses
import math
import select
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from h2df_common import signals
from h2df_common.msgtypes import message_class
from h2df_common.config import HELP
from h2df_plant.virtual_engine import VirtualEngine, VirtualEngineParams

from h2df_mabx_bridge.codec import ActuationCommand, CycleReport, Heartbeat, Mode, Role, encode
from h2df_mabx_bridge.faults import FaultConfig, FaultInjector
from h2df_mabx_bridge.link import LinkConfig, ReceiveLink

EngineCycle = message_class("h2df_msgs/msg/EngineCycle")
"""The rosbags EngineCycle class, for its STATUS_* and SAFETY_STOP_* constants (defined once, in the .msg file)."""
CLOCKS = ("realtime", "lockstep")
MAX_WAIT_S = 0.1
"""Longest the server waits for a datagram before it looks again whether to stop."""


@dataclass(frozen=True)
class VirtualMabxConfig:
    """How the virtual MABX listens, clocks its cycles and misbehaves."""

    address: str = field(default="127.0.0.1", metadata={HELP: "address to bind (127.0.0.1: this machine only)"})
    port: int = field(default=50100, metadata={HELP: "UDP port to listen on; 0: any free port"})
    host_address: str = field(default="", metadata={
        HELP: "with host_port, where cycle reports go; unset: to the sender of the latest valid datagram from a host"})
    host_port: int = field(default=0, metadata={HELP: "UDP port of host_address; 0: unset"})
    clock: str = field(default="realtime", metadata={
        HELP: f"realtime: one cycle every {signals.CYCLE_TIME_S} s; lockstep: the next cycle as soon as its command "
              "arrived"})
    deadline_s: float = field(default=0.5, metadata={
        HELP: "lockstep: longest wait for the next cycle's command before the base calibration runs it; "
              "both clocks: a command delayed longer is late"})
    timeout_s: float = field(default=1.0, metadata={HELP: "a host silent this long counts as a timeout"})
    heartbeat_period_s: float = field(default=0.5, metadata={HELP: "time between heartbeats to the host"})
    cycles: int = field(default=0, metadata={HELP: "stop after this many cycles; 0: run until stopped"})
    seed: int = field(default=0, metadata={HELP: "seed of the engine's variability and of the faults"})
    load_request_bar: float = field(default=0.0, metadata={
        HELP: "the bench's IMEP request sent with every cycle, bar; 0: none (load_request_valid false)"})
    engine_params: str = field(default="", metadata={
        HELP: "virtual engine parameter file (h2df engine fit); empty: the parameters shipped with h2df_plant"})
    faults: FaultConfig = field(default_factory=FaultConfig)
    """The faults to inject (their options are listed with the others)."""

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"clock={self.clock!r}; use one of {', '.join(CLOCKS)}")
        for name in ("deadline_s", "timeout_s", "heartbeat_period_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name}={getattr(self, name)}: must be above 0 s")
        for name, unset in (("port", "any free port"), ("host_port", "unset")):
            if not 0 <= getattr(self, name) <= 65535:
                raise ValueError(f"{name}={getattr(self, name)}: must be a UDP port, 1..65535 (0: {unset})")
        if self.seed < 0:
            raise ValueError(f"seed={self.seed}: must be at least 0")
        if self.cycles < 0:
            raise ValueError(f"cycles={self.cycles}: must be at least 0 (0: run until stopped)")
        if not (self.load_request_bar >= 0.0 and math.isfinite(self.load_request_bar)):
            raise ValueError(f"load_request_bar={self.load_request_bar}: must be a finite IMEP >= 0 bar (0: none)")

    @staticmethod
    def options() -> list[dataclasses.Field]:
        """Every option, the fault options included, as dataclass fields with a default and ``metadata[HELP]``."""
        own = [f for f in dataclasses.fields(VirtualMabxConfig) if f.name != "faults"]
        return own + list(dataclasses.fields(FaultConfig))

    @classmethod
    def from_options(cls, values: dict[str, object]) -> VirtualMabxConfig:
        """The config of option name -> value (missing ones at their default); ``ValueError`` says what is wrong."""
        fault_names = {f.name for f in dataclasses.fields(FaultConfig)}
        faults = FaultConfig(**{k: v for k, v in values.items() if k in fault_names})
        return cls(**{k: v for k, v in values.items() if k not in fault_names}, faults=faults)


@dataclass
class ServerCounters:
    """What the virtual MABX has done so far."""

    cycles: int = 0
    """Engine cycles run."""
    commands_applied: int = 0
    """Cycles that applied the host's command."""
    fallback_cycles: int = 0
    """Cycles that ran the base calibration (no command in time, fallback requested, or after a level-2 stop)."""
    fallback_requested: int = 0
    """Commands that asked for the base calibration (mode REQUEST_FALLBACK)."""
    commands_too_late: int = 0
    """Commands for a cycle that had already run."""
    saturated_cycles: int = 0
    """Cycles with an actuator clipped to its bound."""
    range_stops_level1: int = 0
    """Cycles with an output above its soft limit."""
    range_stops_level2: int = 0
    """Cycles with an output above its hard limit (the next cycle runs the base calibration)."""
    send_errors: int = 0
    """Datagrams the socket refused to send."""


class VirtualMabx:
    """A UDP server that runs the virtual engine one cycle at a time, as the MABX does on the bench."""

    def __init__(self, config: VirtualMabxConfig) -> None:
        """Bind the socket and set up the engine.

        ``ValueError`` if the address cannot be bound or the parameter file is
        damaged, ``FileNotFoundError`` if that file is missing.
        """
        self.config = config
        params = VirtualEngineParams.load(config.engine_params) if config.engine_params else None
        self.engine = VirtualEngine(params, seed=config.seed)
        self.engine.reset(actuation=signals.BASE_CALIBRATION)
        self.faults = FaultInjector(config.faults, np.random.default_rng([config.seed, 1]))
        self.counters = ServerCounters()
        self._lock = threading.Lock()  # serve() runs in its own thread; status() may be called from another
        self._start_s = time.monotonic()
        self.link = ReceiveLink(ActuationCommand, Role.HOST,
                                LinkConfig(timeout_s=config.timeout_s, deadline_s=config.deadline_s), self._now())
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._socket.bind((config.address, config.port))
        except OSError as error:
            self._socket.close()
            raise ValueError(f"cannot listen on {config.address}:{config.port} ({error}); choose another port "
                             "or address") from None
        self._socket.setblocking(False)
        self.address: tuple[str, int] = self._socket.getsockname()
        """The (address, port) the server listens on."""
        self._host = (config.host_address, config.host_port) if config.host_address and config.host_port else None
        self._command: ActuationCommand | None = None
        self._next_cycle = 0
        self._first_cycle_s: float | None = None
        self._last_cycle_s = 0.0
        self._cut_to_base = False
        self._next_heartbeat_s = 0.0

    @property
    def finished(self) -> bool:
        """True once the configured number of cycles ran and every report went out."""
        return 0 < self.config.cycles <= self._next_cycle and self.faults.idle

    def serve(self, stop: threading.Event, until_finished: bool = True) -> None:
        """Run until ``stop`` is set (or, with ``until_finished``, until :attr:`finished`); then close the socket.

        Without ``until_finished`` it keeps answering with heartbeats after the last cycle, as an idle MABX does.
        """
        try:
            while not stop.is_set() and not (until_finished and self.finished):
                now = self._now()
                wait_s = min(max(self._next_event_s() - now, 0.0), MAX_WAIT_S)
                readable, _, _ = select.select([self._socket], [], [], wait_s)
                with self._lock:
                    now = self._now()
                    if readable:
                        self._receive_all(now)
                    if now >= self._cycle_due_s():
                        self._run_cycle(now)
                    for datagram in self.faults.due(now):
                        self._send(datagram)
                    if self._host is not None and now >= self._next_heartbeat_s:
                        self._send_heartbeat(now)
        finally:
            self._socket.close()

    def status(self) -> dict[str, object]:
        """Everything worth watching, flat: server counters, injected faults (``injected_*``), receive counters
        of what came from the host (``from_host_*``) and the host link's state."""
        with self._lock:
            now = self._now()
            return {"clock": self.config.clock, "host": "" if self._host is None else "%s:%d" % self._host,
                    "host_link": self.link.state(now).value, "finished": self.finished,
                    **dataclasses.asdict(self.counters),
                    **{f"injected_{k}": v for k, v in self.faults.as_dict().items()},
                    **{f"from_host_{k}": v for k, v in self.link.counters.as_dict().items()}}

    def _now(self) -> float:
        return time.monotonic() - self._start_s

    def _cycles_left(self) -> bool:
        return self.config.cycles == 0 or self._next_cycle < self.config.cycles

    def _cycle_due_s(self) -> float:
        """When the next cycle runs (infinity while there is no host or no cycle left)."""
        if self._host is None or not self._cycles_left():
            return math.inf
        if self._first_cycle_s is None:
            return 0.0
        if self.config.clock == "realtime":
            return self._first_cycle_s + self._next_cycle * signals.CYCLE_TIME_S
        if self._command is not None and self._command.cycle == self._next_cycle:
            return 0.0
        return self._last_cycle_s + self.config.deadline_s

    def _next_event_s(self) -> float:
        """The next time something is to be done: a cycle, a queued datagram, a heartbeat."""
        release_s = self.faults.next_release_s
        events = [self._cycle_due_s(), math.inf if release_s is None else release_s]
        if self._host is not None:
            events.append(self._next_heartbeat_s)
        return min(events)

    def _receive_all(self, now: float) -> None:
        """Read every waiting datagram; keep the newest command, learn where the host is."""
        while True:
            try:
                datagram, sender = self._socket.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # an ICMP error from an earlier send; nothing to read
                continue
            message = self.link.receive(datagram, now)
            if message is None:
                continue
            if not (self.config.host_address and self.config.host_port):
                self._host = sender
            if isinstance(message, ActuationCommand):
                if message.cycle < self._next_cycle:
                    self.counters.commands_too_late += 1
                else:
                    self._command = message

    def _run_cycle(self, now: float) -> None:
        """Run cycle ``_next_cycle`` with its command or the base calibration and send its report."""
        k = self._next_cycle
        command = self._command if self._command is not None and self._command.cycle == k else None
        if command is not None and command.mode == Mode.REQUEST_FALLBACK:
            self.counters.fallback_requested += 1
        apply_command = command is not None and command.mode == Mode.RL_ACTIVE and not self._cut_to_base
        actuation = (np.array([getattr(command, f) for f in signals.ACTUATOR_FIELDS]) if apply_command
                     else signals.BASE_CALIBRATION)
        state = self.engine.step(actuation)

        status = EngineCycle.STATUS_RL_ACTIVE if apply_command else EngineCycle.STATUS_FALLBACK_APPLIED
        if state.saturated:
            status |= EngineCycle.STATUS_ACTUATOR_SATURATED
            self.counters.saturated_cycles += 1
        safety = 0
        if np.any(state.outputs > signals.OUTPUT_SOFT_LIMITS):
            safety |= EngineCycle.SAFETY_STOP_LEVEL1
            self.counters.range_stops_level1 += 1
        if np.any(state.outputs > signals.OUTPUT_HARD_LIMITS):
            safety |= EngineCycle.SAFETY_STOP_LEVEL2
            self.counters.range_stops_level2 += 1
        self._cut_to_base = bool(safety & EngineCycle.SAFETY_STOP_LEVEL2)
        self.counters.cycles += 1
        if apply_command:
            self.counters.commands_applied += 1
        else:
            self.counters.fallback_cycles += 1

        request = self.config.load_request_bar
        report = CycleReport(
            cycle=k, timestamp_us=int(now * 1e6),
            **dict(zip(signals.OUTPUT_FIELDS, state.outputs.tolist())),
            **dict(zip(signals.ACTUATOR_FIELDS, state.applied.tolist())),
            engine_speed_rpm=signals.ENGINE_SPEED_RPM, h2_energy_share_pct=state.h2_energy_share_pct,
            ca50_deg=state.ca50_deg, load_request_imep_bar=request if request > 0.0 else math.nan,
            status_flags=status, safety_stop_flags=safety, load_request_valid=int(request > 0.0))
        self.faults.submit(k, encode(report), now)
        self._next_cycle = k + 1
        self._last_cycle_s = now
        if self._first_cycle_s is None:
            self._first_cycle_s = now
        if not self._cycles_left():
            self.faults.release_held(now)

    def _send_heartbeat(self, now: float) -> None:
        self._next_heartbeat_s = now + self.config.heartbeat_period_s
        if not self.faults.is_silent(self._next_cycle - 1):
            self._send(encode(Heartbeat(cycle=max(self._next_cycle - 1, 0), timestamp_us=int(now * 1e6),
                                        role=Role.MABX)))

    def _send(self, datagram: bytes) -> None:
        try:
            self._socket.sendto(datagram, self._host)
        except OSError:
            self.counters.send_errors += 1
