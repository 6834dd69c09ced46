"""The MABX UDP protocol: one datagram per message, encoded and decoded here and nowhere else.

Every datagram is a 24-byte header, a fixed-layout payload and a CRC-32, all
in network byte order (big-endian); ``docs/mabx_protocol.md`` has the byte
tables (``python -m h2df_mabx_bridge.codec`` prints them from the layout
tables below).

- MABX -> host: :class:`CycleReport`, the outputs of engine cycle k, the
  actuation applied in it and its context.
- host -> MABX: :class:`ActuationCommand`, the actuation for cycle k+1.
- both ways: :class:`Heartbeat`.

The layout tables (``CYCLE_REPORT_FIELDS``, ``ACTUATION_COMMAND_FIELDS``,
``HEARTBEAT_FIELDS``) are the one place a rig with a different Simulink
packing changes: field order and ``struct`` codes (``d`` float64, ``f``
float32, ...) follow from them, and so do the message classes, whose fields
are named like the ROS message fields (``imep_bar``, ``doi_main_ms``, ...).

:func:`decode` raises only :class:`CodecError` for any input; its ``reason``
says which check failed. :func:`encode` refuses, with the same error, a
message that :func:`decode` would reject.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

from h2df_common import signals
from h2df_common.msgtypes import message_class

MAGIC = b"H2MX"
"""First four bytes of every datagram."""
VERSION = 1
"""Protocol version; a datagram of another version is rejected."""

HEADER = struct.Struct("!4sBBHQQ")
"""magic, version, message type, length of the whole datagram in bytes, cycle, sender timestamp in microseconds."""
ENGINE_CYCLE = "h2df_msgs/msg/EngineCycle"
"""The message type whose STATUS_* and SAFETY_STOP_* constants the cycle report's flags are (its .msg file)."""
CRC = struct.Struct("!I")
"""CRC-32 (``zlib.crc32``) of every byte before it: header and payload."""


class Reason(enum.Enum):
    """Why a datagram was rejected; the value names the receive counter that counts it."""

    BAD_LENGTH = "bad_length"
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"
    UNKNOWN_TYPE = "unknown_type"
    BAD_CRC = "bad_crc"
    BAD_VALUE = "bad_value"


class CodecError(ValueError):
    """A datagram (or a message to encode) that breaks the protocol; ``reason`` says how."""

    def __init__(self, reason: Reason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason


class Mode(enum.IntEnum):
    """What the host asks of the MABX for the commanded cycle."""

    RL_ACTIVE = 1
    """Apply the commanded actuation."""
    REQUEST_FALLBACK = 2
    """Apply the MABX's own base calibration; the actuation fields are ignored (may be NaN)."""


class Role(enum.IntEnum):
    """Who sent a heartbeat."""

    MABX = 1
    HOST = 2


@dataclass(frozen=True)
class Rule:
    """Which values of a field are valid."""

    text: str
    """The rule in words, for error messages and the protocol document."""
    test: Callable[[Any], bool]
    """True for a valid value."""


FINITE = Rule("finite", math.isfinite)
FINITE_OR_NAN = Rule("finite or NaN", lambda x: not math.isinf(x))
BOOLEAN = Rule("0 or 1", lambda x: x in (0, 1))
ANY = Rule("any", lambda x: True)


def bits_of(msgtype: str, prefix: str) -> Rule:
    """Only the bits that the message type ``msgtype`` (e.g. ``"h2df_msgs/msg/EngineCycle"``) defines as constants
    named ``prefix*`` may be set."""
    constants = message_class(msgtype)
    mask = 0
    for name in dir(constants):
        if name.startswith(prefix):
            mask |= getattr(constants, name)
    return Rule(f"only {msgtype.rsplit('/', 1)[-1]}.{prefix}* bits (mask 0x{mask:x})", lambda x: x & ~mask == 0)


def one_of(values: type[enum.IntEnum]) -> Rule:
    """Only the values of the enum ``values``."""
    allowed = frozenset(int(v) for v in values)
    names = ", ".join(f"{int(v)} {v.name}" for v in values)
    return Rule(f"one of {names}", lambda x: x in allowed)


@dataclass(frozen=True)
class Field:
    """One payload field on the wire."""

    name: str
    """Attribute of the message class, unit in the name as in the ROS messages (e.g. ``imep_bar``)."""
    code: str
    """``struct`` format code: ``d`` float64, ``f`` float32, ``B`` uint8, ``I`` uint32, ``Q`` uint64."""
    rule: Rule
    """Which values are valid."""
    description: str
    """What the field is, with its unit."""


CYCLE_REPORT_FIELDS: tuple[Field, ...] = (
    *(Field(o.field, "d", FINITE, f"{o.description}, measured in cycle k") for o in signals.OUTPUTS),
    *(Field(a.field, "d", FINITE, f"{a.description}, applied in cycle k") for a in signals.ACTUATORS),
    Field("engine_speed_rpm", "d", FINITE, "engine speed"),
    Field("h2_energy_share_pct", "d", FINITE_OR_NAN, "hydrogen share of the fuel energy; NaN when unknown"),
    Field("ca50_deg", "d", FINITE_OR_NAN, "crank angle of 50 % mass fraction burned after TDC; NaN when unknown"),
    Field("load_request_imep_bar", "d", FINITE_OR_NAN,
          "the bench's load request (IMEP) for cycle k+1; finite when load_request_valid is 1, else NaN"),
    Field("status_flags", "I", bits_of(ENGINE_CYCLE, "STATUS_"), "EngineCycle.STATUS_* bits"),
    Field("safety_stop_flags", "I", bits_of(ENGINE_CYCLE, "SAFETY_STOP_"), "EngineCycle.SAFETY_STOP_* bits"),
    Field("load_request_valid", "B", BOOLEAN, "1 when the bench sent a load request with this report"),
)
"""Payload of a :class:`CycleReport` (MABX -> host); the header's cycle is k."""

ACTUATION_COMMAND_FIELDS: tuple[Field, ...] = (
    Field("answers_cycle", "Q", ANY, "the cycle k whose report this command answers"),
    *(Field(a.field, "d", FINITE_OR_NAN, f"{a.description} to apply; finite unless mode is REQUEST_FALLBACK")
      for a in signals.ACTUATORS),
    Field("mode", "B", one_of(Mode), "what the MABX is to apply (Mode)"),
)
"""Payload of an :class:`ActuationCommand` (host -> MABX); the header's cycle is the one it is for, k+1."""

HEARTBEAT_FIELDS: tuple[Field, ...] = (
    Field("role", "B", one_of(Role), "who sent it (Role)"),
)
"""Payload of a :class:`Heartbeat` (both ways); the header's cycle is the latest cycle the sender sent or received."""


def _message_class(name: str, fields: tuple[Field, ...], doc: str) -> type:
    """A frozen dataclass with the header fields ``cycle`` and ``timestamp_us``, then one attribute per field."""
    attributes = [("cycle", int), ("timestamp_us", int)] + [(f.name, float if f.code in "df" else int) for f in fields]
    cls = dataclasses.make_dataclass(name, attributes, frozen=True)
    cls.__module__ = __name__
    cls.__doc__ = doc
    return cls


CycleReport = _message_class("CycleReport", CYCLE_REPORT_FIELDS, (
    "MABX -> host: engine cycle ``cycle`` (k) as measured, with the actuation applied in it. "
    "``timestamp_us``: the MABX's clock at the end of the cycle."))
ActuationCommand = _message_class("ActuationCommand", ACTUATION_COMMAND_FIELDS, (
    "host -> MABX: the actuation for cycle ``cycle`` (k+1), answering the report of ``answers_cycle`` (k). "
    "``timestamp_us``: the host's clock when it was sent."))
Heartbeat = _message_class("Heartbeat", HEARTBEAT_FIELDS, (
    "Both ways: the sender is alive; ``cycle`` is the latest cycle it sent (MABX) or received (host)."))

Message = CycleReport | ActuationCommand | Heartbeat
"""Any message of the protocol."""


def _check_cycle_report(report: Message) -> str | None:
    if report.load_request_valid and not math.isfinite(report.load_request_imep_bar):
        return f"load_request_valid with load_request_imep_bar={report.load_request_imep_bar}"
    return None


def _check_actuation_command(command: Message) -> str | None:
    if command.answers_cycle >= command.cycle:
        return f"answers_cycle={command.answers_cycle} is not before cycle={command.cycle}"
    if command.mode == Mode.RL_ACTIVE:
        for a in signals.ACTUATORS:
            if not math.isfinite(getattr(command, a.field)):
                return f"{a.field}={getattr(command, a.field)} with mode RL_ACTIVE (must be finite)"
    return None


@dataclass(frozen=True)
class MessageType:
    """How one message class goes on the wire."""

    code: int
    """Value of the header's message-type byte."""
    cls: type
    """The message class."""
    fields: tuple[Field, ...]
    """Its payload layout."""
    check: Callable[[Message], str | None]
    """Checks across fields: what is wrong, or None."""

    @cached_property
    def payload(self) -> struct.Struct:
        """The payload's ``struct``, network byte order, no padding (made once: each datagram uses it)."""
        return struct.Struct("!" + "".join(f.code for f in self.fields))

    @cached_property
    def size(self) -> int:
        """Length of the whole datagram in bytes."""
        return HEADER.size + self.payload.size + CRC.size


MESSAGE_TYPES: tuple[MessageType, ...] = (
    MessageType(1, CycleReport, CYCLE_REPORT_FIELDS, _check_cycle_report),
    MessageType(2, ActuationCommand, ACTUATION_COMMAND_FIELDS, _check_actuation_command),
    MessageType(3, Heartbeat, HEARTBEAT_FIELDS, lambda message: None),
)
_BY_CODE = {t.code: (t, t.payload) for t in MESSAGE_TYPES}
_BY_CLASS = {t.cls: (t, t.payload) for t in MESSAGE_TYPES}


def _problem(kind: MessageType, message: Message) -> str | None:
    """What makes ``message`` invalid, or None."""
    for f in kind.fields:
        value = getattr(message, f.name)
        try:
            valid = f.rule.test(value)
        except TypeError:  # not a number at all
            valid = False
        if not valid:
            return f"{f.name}={value!r} (must be {f.rule.text})"
    return kind.check(message)


def encode(message: Message) -> bytes:
    """The datagram of ``message``; ``CodecError`` (``BAD_VALUE``) if :func:`decode` would reject it."""
    entry = _BY_CLASS.get(type(message))
    if entry is None:
        raise CodecError(Reason.UNKNOWN_TYPE, f"{type(message).__name__} is not a protocol message")
    kind, payload = entry
    try:
        problem = _problem(kind, message)
        if problem is None:
            body = (HEADER.pack(MAGIC, VERSION, kind.code, kind.size, message.cycle, message.timestamp_us)
                    + payload.pack(*(getattr(message, f.name) for f in kind.fields)))
    except (TypeError, struct.error) as error:
        problem = str(error)
    if problem is not None:
        raise CodecError(Reason.BAD_VALUE, f"cannot encode {kind.cls.__name__}: {problem}")
    return body + CRC.pack(zlib.crc32(body))


def decode(datagram: bytes) -> Message:
    """The message in ``datagram``; ``CodecError`` for anything that breaks the protocol.

    Checks, in this order: long enough for a header, magic, version, known
    type, length (header field = datagram size = the type's size), CRC,
    field values. The first that fails is the error's ``reason``.
    """
    if len(datagram) < HEADER.size + CRC.size:
        raise CodecError(Reason.BAD_LENGTH, f"{len(datagram)} bytes is shorter than header and CRC")
    magic, version, code, length, cycle, timestamp_us = HEADER.unpack_from(datagram)
    if magic != MAGIC:
        raise CodecError(Reason.BAD_MAGIC, f"magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise CodecError(Reason.BAD_VERSION, f"version {version}, this codec speaks {VERSION}")
    entry = _BY_CODE.get(code)
    if entry is None:
        raise CodecError(Reason.UNKNOWN_TYPE, f"message type {code}")
    kind, payload = entry
    if not length == len(datagram) == kind.size:
        raise CodecError(Reason.BAD_LENGTH, f"{kind.cls.__name__}: length field {length}, datagram "
                                            f"{len(datagram)} bytes, expected {kind.size}")
    (crc,) = CRC.unpack_from(datagram, length - CRC.size)
    if crc != zlib.crc32(memoryview(datagram)[:length - CRC.size]):
        raise CodecError(Reason.BAD_CRC, f"{kind.cls.__name__}: CRC 0x{crc:08x} does not match")
    message = kind.cls(cycle, timestamp_us, *payload.unpack_from(datagram, HEADER.size))
    problem = _problem(kind, message)
    if problem is not None:
        raise CodecError(Reason.BAD_VALUE, f"{kind.cls.__name__}: {problem}")
    return message


_TYPE_NAMES = {"d": "float64", "f": "float32", "B": "uint8", "H": "uint16", "I": "uint32", "Q": "uint64"}


def layout_markdown(cls: type) -> str:
    """The byte table of message class ``cls`` as Markdown, as ``docs/mabx_protocol.md`` shows it."""
    kind, payload = _BY_CLASS[cls]
    rows = ["| offset | size | type | field | valid values | meaning |", "|---|---|---|---|---|---|",
            f"| 0 | {HEADER.size} | header | | type {kind.code}, length {kind.size} | see the header table |"]
    offset = HEADER.size
    for f in kind.fields:
        size = struct.calcsize("!" + f.code)
        rows.append(f"| {offset} | {size} | {_TYPE_NAMES[f.code]} | `{f.name}` | {f.rule.text} | {f.description} |")
        offset += size
    rows.append(f"| {offset} | {CRC.size} | uint32 | CRC-32 | | `zlib.crc32` of bytes 0..{offset - 1} |")
    return "\n".join(rows)


if __name__ == "__main__":
    for message_type in MESSAGE_TYPES:
        print(f"{message_type.cls.__name__} (type {message_type.code}, {message_type.size} bytes)\n")
        print(layout_markdown(message_type.cls), end="\n\n")
