"""The bridge's end of the MABX link without ROS: its socket, the receive loop, heartbeats, and when to report the
link's state.

:class:`BridgeCore` owns the UDP socket. :meth:`BridgeCore.serve`, which the bridge node runs in a thread of its
own, waits on the socket for at most :data:`MAX_WAIT_S` at a time, and

- passes each fresh :class:`~h2df_mabx_bridge.codec.CycleReport` on (a duplicate, reordered, late or invalid
  datagram is counted by the :class:`~h2df_mabx_bridge.link.ReceiveLink` and dropped; a silent MABX sends
  nothing to pass on);
- sends a heartbeat to the MABX every ``heartbeat_period_s``;
- reports the link's :class:`~h2df_common.diagnostics.Health` every :data:`DIAGNOSTICS_PERIOD_S`, and at once
  when the MABX falls silent (ERROR) or talks again. Before its first datagram the MABX is not silent but awaited
  (OK, WARN once the timeout passed): a MABX that has not started yet is no fault.

Until the ``started`` event given to :meth:`BridgeCore.serve` is set (the bridge node's start gate: the graph is
ready), no heartbeat goes out, so a virtual MABX waits for its host, and what arrives is dropped unread by the link
(``dropped_before_start``), so that no cycle reaches the graph before every node listens.

:meth:`BridgeCore.send_actuation`, from any thread, sends the actuation for a cycle as an
:class:`~h2df_mabx_bridge.codec.ActuationCommand` (``REQUEST_FALLBACK`` when its values are not all finite).
What is due when is :meth:`BridgeCore.due`'s, for the time it is given.
"""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

from h2df_common import signals
from h2df_common.diagnostics import ERROR, OK, WARN, Health

from h2df_mabx_bridge.codec import ActuationCommand, CodecError, CycleReport, Heartbeat, Mode, Role, encode
from h2df_mabx_bridge.link import LinkConfig, LinkState, ReceiveLink

MAX_WAIT_S = 0.05
"""Longest the loop waits on the socket before it looks at heartbeats, the link state and ``stop``."""
DIAGNOSTICS_PERIOD_S = 1.0
"""Time between two reports of the link's health."""


@dataclass(frozen=True)
class BridgeConfig:
    """Where the MABX is, where the bridge listens, and when a datagram is late or the MABX silent."""

    mabx_address: str = "127.0.0.1"
    mabx_port: int = 50100
    local_address: str = "127.0.0.1"
    local_port: int = 50101
    """0: any free port."""
    timeout_s: float = 1.0
    deadline_s: float = 0.04
    heartbeat_period_s: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.heartbeat_period_s) and self.heartbeat_period_s > 0.0):
            raise ValueError(f"heartbeat_period_s={self.heartbeat_period_s}: must be above 0 s")
        if not 0 < self.mabx_port < 65536:
            raise ValueError(f"mabx_port={self.mabx_port}: must be a UDP port, 1..65535")
        try:
            socket.inet_aton(self.mabx_address)
        except OSError:
            raise ValueError(f"mabx_address={self.mabx_address!r}: must be an IPv4 address such as "
                             "192.168.140.2") from None
        self.link_config()   # its own checks

    def link_config(self) -> LinkConfig:
        """The receive link's timeout and deadline."""
        return LinkConfig(timeout_s=self.timeout_s, deadline_s=self.deadline_s)


@dataclass(frozen=True)
class Due:
    """What is due at a moment: a heartbeat to send, the link's health to report."""

    heartbeat: bytes | None
    health: Health | None
    changed: bool
    """The link's state changed (the MABX fell silent or talks again); ``health`` is then reported."""


class BridgeCore:
    """The socket to the MABX and everything the bridge does on it, on the clock ``clock`` (seconds)."""

    def __init__(self, config: BridgeConfig, clock: Callable[[], float] = time.monotonic) -> None:
        """Bind the socket; ``ValueError`` that says what to set if the local address cannot be bound."""
        self.config = config
        self._clock = clock
        self._start_s = clock()
        self.link = ReceiveLink(CycleReport, Role.MABX, config.link_config(), self.now(), awaits_first=True)
        self.sent = {"commands_sent": 0, "heartbeats_sent": 0, "send_errors": 0}
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._socket.bind((config.local_address, config.local_port))
        except (OSError, OverflowError) as error:
            self._socket.close()
            raise ValueError(f"cannot receive on {config.local_address}:{config.local_port} ({error}); "
                             "set local_address/local_port to a free address of this machine") from None
        self._socket.setblocking(False)
        self.address: tuple[str, int] = self._socket.getsockname()
        """The (address, port) the bridge receives on."""
        self._mabx = (config.mabx_address, config.mabx_port)
        self._send_lock = threading.Lock()   # send_actuation comes from another thread than serve
        self._silent = False
        self.dropped_before_start = 0
        self._next_heartbeat_s = self._next_health_s = self.now()

    def now(self) -> float:
        """Seconds since the core started, on its clock."""
        return self._clock() - self._start_s

    def receive(self, datagram: bytes, now_s: float) -> CycleReport | None:
        """The report in ``datagram`` if it is a fresh cycle report, else ``None`` (counted by the link)."""
        message = self.link.receive(datagram, now_s)
        return message if isinstance(message, CycleReport) else None

    def send_actuation(self, cycle: int, answers_cycle: int, values: Sequence[float]) -> None:
        """Send the actuation ``values`` (``signals.ACTUATOR_FIELDS`` order) for ``cycle``; non-finite values ask
        for the MABX's base calibration. ``CodecError`` (counted in ``send_errors``) if it cannot be encoded."""
        finite = all(math.isfinite(v) for v in values)
        command = ActuationCommand(
            cycle=cycle, timestamp_us=int(self.now() * 1e6), answers_cycle=answers_cycle,
            **dict(zip(signals.ACTUATOR_FIELDS, values if finite else [math.nan] * len(values))),
            mode=Mode.RL_ACTIVE if finite else Mode.REQUEST_FALLBACK)
        try:
            datagram = encode(command)
        except CodecError:
            with self._send_lock:
                self.sent["send_errors"] += 1
            raise
        self._send(datagram, "commands_sent")

    def due(self, now_s: float) -> Due:
        """What is due at ``now_s``; each heartbeat and report is due once (call it in time order)."""
        heartbeat = None
        if now_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = now_s + self.config.heartbeat_period_s
            heartbeat = encode(Heartbeat(cycle=self.link.newest_cycle or 0, timestamp_us=int(now_s * 1e6),
                                         role=Role.HOST))
        silent = self.link.state(now_s) == LinkState.SILENT
        changed = silent != self._silent
        if changed:
            self._silent = silent
            self._next_health_s = now_s
        health = None
        if now_s >= self._next_health_s:
            self._next_health_s = now_s + DIAGNOSTICS_PERIOD_S
            health = self.health(now_s)
        return Due(heartbeat, health, changed)

    def health(self, now_s: float) -> Health:
        """The link at ``now_s``: ERROR while the MABX is silent, WARN while its first datagram is overdue, else OK;
        the receive and send counters."""
        link, counters = self.link, self.link.counters
        state = link.state(now_s)
        if state == LinkState.WAITING:
            level = WARN if now_s > link.config.timeout_s else OK
            message = (f"no datagram from the MABX {self._mabx[0]}:{self._mabx[1]} yet "
                       f"({now_s:.1f} s since the bridge started)")
        elif state == LinkState.SILENT:
            level = ERROR
            message = (f"MABX {self._mabx[0]}:{self._mabx[1]} silent for {link.silent_for_s(now_s):.1f} s "
                       f"(timeout {link.config.timeout_s} s); no engine cycle is forwarded")
        elif link.newest_cycle is None:
            level, message = OK, "no cycle from the MABX yet"
        else:
            level = OK
            message = (f"cycle {link.newest_cycle}, {counters.accepted} forwarded, {counters.gaps} missed, "
                       f"{counters.rejected} rejected")
        with self._send_lock:
            sent = dict(self.sent)
        return Health(level, message, {
            "state": state.value, "newest_cycle": -1 if link.newest_cycle is None else link.newest_cycle,
            "silent_for_s": link.silent_for_s(now_s), **counters.as_dict(), **sent,
            "dropped_before_start": self.dropped_before_start})

    def serve(self, stop: threading.Event, on_cycle: Callable[[CycleReport], None],
              on_health: Callable[[Health, bool], None], started: threading.Event | None = None) -> None:
        """Until ``stop`` is set (also by ``on_cycle``: no report is passed on after the one that set it): each fresh
        report to ``on_cycle``, heartbeats out, the health to ``on_health`` (with whether the link's state changed);
        then close the socket. Before ``started`` is set
        (``None``: at once) nothing is sent and what arrives is dropped; the first heartbeat goes out as it is
        set."""
        holding = started is not None
        try:
            while not stop.is_set():
                if holding and started.is_set():
                    holding = False
                    self._next_heartbeat_s = self.now()
                wait_s = min(self._next_heartbeat_s, self._next_health_s) - self.now()
                readable, _, _ = select.select([self._socket], [], [], min(max(wait_s, 0.0), MAX_WAIT_S))
                if readable and holding:
                    self.dropped_before_start += sum(1 for _ in self._datagrams())
                elif readable:
                    for datagram in self._datagrams():
                        if (report := self.receive(datagram, self.now())) is not None:
                            on_cycle(report)
                        if stop.is_set():   # on_cycle may end the loop (the last cycle forwarded): none after it
                            break
                if stop.is_set():
                    break
                due = self.due(self.now())
                if due.heartbeat is not None and not holding:
                    self._send(due.heartbeat, "heartbeats_sent")
                if due.health is not None:
                    on_health(due.health, due.changed)
        finally:
            self.close()

    def close(self) -> None:
        """Close the socket (``serve`` does at its end)."""
        self._socket.close()

    def _datagrams(self) -> Iterator[bytes]:
        """Every datagram waiting on the socket, as each is read."""
        while True:
            try:
                datagram, _ = self._socket.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # an ICMP error from an earlier send (MABX port closed); nothing to read
                continue
            yield datagram

    def _send(self, datagram: bytes, counter: str) -> None:
        with self._send_lock:
            try:
                self._socket.sendto(datagram, self._mabx)
                self.sent[counter] += 1
            except OSError:
                self.sent["send_errors"] += 1
