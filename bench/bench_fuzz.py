"""The bridge's receive path fuzzed: a million datagrams through decode, the receive link and the messages it publishes.

The path is what ``bridge_node`` runs for every datagram off its socket:
``ReceiveLink.receive`` (decode, then accept or reject; every datagram lands
in exactly one counter) and, for a fresh cycle report,
``bridge_node.cycle_messages`` and the CDR serialisation that publishing does.
The inputs come from a seeded NumPy generator, one kind per input, each kind
with the counter it must land in (``KINDS``):

    random             random bytes, 0..200 of them                        any of the codec's reasons
    bit_flips          1-3 bits flipped after the header's type and length  bad_crc
    truncated          a valid report cut short                             bad_length
    extended           a valid report with bytes appended                   bad_length
    bad_magic          the magic replaced                                   bad_magic
    bad_version        another protocol version                             bad_version
    unknown_type       a message type the codec does not know               unknown_type
    bad_length_field   the header's length field wrong, CRC valid           bad_length
    bad_crc            the CRC replaced                                     bad_crc
    non_finite         NaN or +-inf where the field must be finite, CRC valid   bad_value
    bad_flags          an undefined status or safety-stop bit, CRC valid    bad_value
    bad_boolean        load_request_valid not 0 or 1, or 1 without a finite request, CRC valid   bad_value
    bad_role           a heartbeat of an undefined role, CRC valid          bad_value
    host_heartbeat     a valid heartbeat of the host (the bridge's own role)   unexpected
    actuation_command  a valid command (host -> MABX: the other direction)  unexpected
    heartbeat          a valid heartbeat of the MABX                        heartbeats
    old_cycle          a valid report of a cycle below the newest           duplicates or reorders (link rule)
    far_jump           a valid report of a cycle more than max_jump from the newest, never the next of
                       a new numbering (1..max_jump above the far one before)   implausible_jumps
    late               a valid report of a new cycle, sent 0.5 s before it arrives   late
    extreme            a valid report of a new cycle with extreme values    accepted
                       (largest and smallest doubles, signed zeros, NaN where allowed, every flag bit)
    fresh              a valid report of a new cycle (sometimes after a gap)   accepted

and, last, a new numbering: ``resync_after`` reports in a row up to the last
cycle number (2^64 - 1), with a load request: the first ones land in
implausible_jumps, the last is accepted (the link's one resync) and published
without a next cycle's reference.

A crash is any exception on the path (the codec's ``CodecError`` never
leaves the link). Goals: zero crashes and zero misfiled inputs (counted
anywhere but where their kind belongs), so that the rejection counters add up
to the invalid inputs and every valid report is accepted or counted as the
duplicate, reorder, implausible jump or late one it is, and one resync (the
last numbering's). ``bench_mabx.py`` runs the same fuzz.

    python bench/bench_fuzz.py [--inputs N] [--seed S] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import math
import operator
import pathlib
import struct
import time
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
from builtin_interfaces.msg import Time
from h2df_msgs.msg import EngineCycle
from h2df_common import signals
from rclpy.serialization import serialize_message
from tqdm import tqdm

from h2df_mabx_bridge.bridge_node import LAST_CYCLE, cycle_messages
from h2df_mabx_bridge.codec import (CRC, CYCLE_REPORT_FIELDS, FINITE, FINITE_OR_NAN, HEADER, MAGIC, VERSION,
                                    ActuationCommand, CycleReport, Heartbeat, Mode, Reason, Role, encode)
from h2df_mabx_bridge.link import SEEN_WINDOW, LinkConfig, ReceiveLink
from timing import machine, write_result

GOALS = {"crashes": 0, "misfiled": 0}
CODEC_REASONS = tuple(reason.value for reason in Reason)
DATAGRAM_COUNTERS = ("accepted", "heartbeats", *CODEC_REASONS, "unexpected", "duplicates", "reorders",
                     "implausible_jumps", "late")
"""The link's counters of which every datagram lands in exactly one."""
ANY_REASON = "any codec reason"
"""Where a random datagram must land: one of ``CODEC_REASONS``."""
LATE_BY_S = 0.5
"""How much longer than the others a late report was under way (the bridge's deadline is 0.04 s)."""
FIRST_CYCLE = 100
"""The first cycle number, far enough from 0 that a late report's timestamp stays positive."""
LINK = LinkConfig()
"""The bridge's receive settings (its defaults): the link the datagrams go through."""
EXTREMES = (0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1e-300, -1e300, 1.7976931348623157e308,
            -1.7976931348623157e308)
"""Finite doubles at the edges: subnormal, smallest normal, largest, signed zero."""

_offsets = np.cumsum([HEADER.size] + [struct.calcsize("!" + f.code) for f in CYCLE_REPORT_FIELDS])
OFFSET = {f.name: int(offset) for f, offset in zip(CYCLE_REPORT_FIELDS, _offsets)}
"""Byte offset of each cycle report field in the datagram, from the codec's layout table."""
FIELD = {f.name: f for f in CYCLE_REPORT_FIELDS}
STAMP = Time(sec=1, nanosec=0)


@dataclass
class FuzzConfig:
    """How many inputs, from which seed."""

    inputs: int = 1_000_000
    """Datagrams through the receive path."""
    seed: int = 0
    """Seed of the generator."""

    def __post_init__(self) -> None:
        if self.inputs <= LINK.resync_after:
            raise ValueError(f"inputs={self.inputs}: must be above {LINK.resync_after}, the last numbering's reports")


def resign(datagram: bytearray) -> bytes:
    """``datagram`` with its CRC recomputed, so that only the later checks can reject it."""
    datagram[-CRC.size:] = CRC.pack(zlib.crc32(datagram[:-CRC.size]))
    return bytes(datagram)


def written(datagram: bytes, field: str, value) -> bytes:
    """A cycle report datagram with ``field`` set to ``value`` (in its wire type) and a valid CRC."""
    data = bytearray(datagram)
    struct.pack_into("!" + FIELD[field].code, data, OFFSET[field], value)
    return resign(data)


def defined_bits(field: str) -> list[int]:
    """The flag bits the codec accepts in ``field``."""
    return [1 << bit for bit in range(32) if FIELD[field].rule.test(1 << bit)]


FLAG_BITS = {name: defined_bits(name) for name in ("status_flags", "safety_stop_flags")}
FINITE_FIELDS = [f.name for f in CYCLE_REPORT_FIELDS if f.rule is FINITE]
NAN_ALLOWED_FIELDS = [f.name for f in CYCLE_REPORT_FIELDS if f.rule is FINITE_OR_NAN]


def report(cycle: int, timestamp_us: int, values: dict) -> bytes:
    """The datagram of a valid cycle report."""
    return encode(CycleReport(cycle=cycle, timestamp_us=timestamp_us, **values))


def ordinary_values(rng: np.random.Generator) -> dict:
    """Field values of a valid report as an engine sends them: in range, a load request in one of two."""
    request = rng.random() < 0.5
    return {**dict(zip(signals.OUTPUT_FIELDS, rng.uniform(0.0, 10.0, 4).tolist())),
            **dict(zip(signals.ACTUATOR_FIELDS, rng.uniform(signals.ACTUATOR_LOWER, signals.ACTUATOR_UPPER).tolist())),
            "engine_speed_rpm": signals.ENGINE_SPEED_RPM, "h2_energy_share_pct": 50.0, "ca50_deg": math.nan,
            "load_request_imep_bar": float(rng.uniform(4.0, 9.0)) if request else math.nan,
            "status_flags": EngineCycle.STATUS_RL_ACTIVE, "safety_stop_flags": 0, "load_request_valid": int(request)}


def extreme_values(rng: np.random.Generator) -> dict:
    """Field values of a valid report at the edges of what the codec accepts."""
    values = {name: EXTREMES[rng.integers(len(EXTREMES))] for name in FINITE_FIELDS}
    for name in NAN_ALLOWED_FIELDS:
        values[name] = (math.nan, *EXTREMES)[rng.integers(len(EXTREMES) + 1)]
    for name, bits in FLAG_BITS.items():
        values[name] = sum(bits) if rng.random() < 0.5 else int(rng.choice(bits))
    values["load_request_valid"] = int(math.isfinite(values["load_request_imep_bar"]) and rng.random() < 0.8)
    return values


class Stream:
    """The datagrams off the wire, one kind at a time, and what the link knows so far (to tell which counter)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.newest = FIRST_CYCLE - 1    # the highest cycle sent so far
        self.seen = set()                # cycles sent, within the link's window below the newest
        self.now_s = self.newest * signals.CYCLE_TIME_S
        self.template = report(self.newest, 0, ordinary_values(rng))   # a valid report to mutate
        self.far = None                  # the far_jump cycle sent since the last cycle of the followed numbering

    def _new_cycle(self, values: dict, late: bool = False) -> bytes:
        """A report of a cycle above the newest (one in five after a gap of 1-2), arriving now."""
        self.newest += 1 if self.rng.random() < 0.8 else int(self.rng.integers(2, 4))
        self.far = None
        self.seen = {c for c in self.seen if self.newest - c < SEEN_WINDOW}
        self.seen.add(self.newest)
        self.now_s = self.newest * signals.CYCLE_TIME_S
        sent_s = self.now_s - (LATE_BY_S if late else 0.0)
        self.template = report(self.newest, int(sent_s * 1e6), values)
        return self.template

    def _old_cycle(self) -> tuple[bytes, str]:
        """A report of a cycle below the newest: a duplicate if it arrived within the window, else a reorder."""
        cycle = self.newest - int(self.rng.integers(1, SEEN_WINDOW + 20))
        counter = "duplicates" if cycle in self.seen else "reorders"
        self.far = None
        if self.newest - cycle < SEEN_WINDOW:
            self.seen.add(cycle)
        return report(cycle, int(cycle * signals.CYCLE_TIME_S * 1e6), ordinary_values(self.rng)), counter

    def _far_cycle(self) -> bytes:
        """A report of a cycle more than max_jump from the newest (behind it where there is room, else ahead),
        arriving now; never 1..max_jump above the far cycle before it, so that no new numbering begins."""
        if self.newest > LINK.max_jump and self.rng.random() < 0.5:
            cycle = int(self.rng.integers(0, self.newest - LINK.max_jump))
        else:
            cycle = self.newest + LINK.max_jump + 1 + int(self.rng.integers(0, 1 << 32))
        if self.far is not None and 0 < cycle - self.far <= LINK.max_jump:
            cycle = self.far   # the same again: not the next of a numbering
        self.far = cycle
        return report(cycle, int(self.now_s * 1e6), ordinary_values(self.rng))

    def _mutated(self, offset: int, value: bytes, sign: bool) -> bytes:
        data = bytearray(self.template)
        data[offset:offset + len(value)] = value
        return resign(data) if sign else bytes(data)

    def _other(self, allowed: int, start: int, stop: int) -> int:
        """A random integer in ``start..stop-1`` other than ``allowed`` (which lies in that range)."""
        value = int(self.rng.integers(start, stop - 1))
        return value + (value >= allowed)

    def make(self, kind: str) -> tuple[bytes, str]:
        """An input of ``kind`` and the counter it must land in."""
        rng, template = self.rng, self.template
        expected = KINDS[kind]
        if kind == "random":
            return rng.bytes(int(rng.integers(0, 201))), expected
        if kind == "bit_flips":
            data = bytearray(template)
            start = 8 * 8   # after magic, version, type and length: what only the CRC guards
            for bit in start + rng.choice(len(data) * 8 - start, size=int(rng.integers(1, 4)), replace=False):
                data[bit // 8] ^= 1 << (bit % 8)
            return bytes(data), expected
        if kind == "truncated":
            return template[:int(rng.integers(0, len(template)))], expected
        if kind == "extended":
            return template + rng.bytes(int(rng.integers(1, 64))), expected
        if kind == "bad_magic":
            magic = rng.bytes(4)
            return self._mutated(0, magic if magic != MAGIC else b"H2DF", sign=True), expected
        if kind == "bad_version":
            return self._mutated(4, bytes([self._other(VERSION, 0, 256)]), sign=True), expected
        if kind == "unknown_type":
            code = int(rng.integers(4, 256)) if rng.random() < 0.9 else 0
            return self._mutated(5, bytes([code]), sign=True), expected
        if kind == "bad_length_field":
            return self._mutated(6, struct.pack("!H", self._other(len(template), 0, 1 << 16)), sign=True), expected
        if kind == "bad_crc":
            (crc,) = CRC.unpack_from(template, len(template) - CRC.size)
            return self._mutated(len(template) - CRC.size, CRC.pack(self._other(crc, 0, 1 << 32)), sign=False), expected
        if kind == "non_finite":
            if rng.random() < 0.7:
                field, value = FINITE_FIELDS[rng.integers(len(FINITE_FIELDS))], (math.nan, math.inf, -math.inf)
            else:
                field, value = NAN_ALLOWED_FIELDS[rng.integers(len(NAN_ALLOWED_FIELDS))], (math.inf, -math.inf)
            return written(template, field, value[rng.integers(len(value))]), expected
        if kind == "bad_flags":
            field = ("status_flags", "safety_stop_flags")[rng.integers(2)]
            undefined = [1 << bit for bit in range(32) if (1 << bit) not in FLAG_BITS[field]]
            return written(template, field, int(rng.choice(undefined))), expected
        if kind == "bad_boolean":
            if rng.random() < 0.5:
                return written(template, "load_request_valid", int(rng.integers(2, 256))), expected
            return written(written(template, "load_request_valid", 1), "load_request_imep_bar", math.nan), expected
        if kind == "bad_role":
            data = bytearray(encode(Heartbeat(cycle=self.newest, timestamp_us=int(self.now_s * 1e6), role=Role.MABX)))
            data[HEADER.size] = int(rng.integers(3, 256)) if rng.random() < 0.9 else 0   # roles are 1 and 2
            return resign(data), expected
        if kind == "host_heartbeat":
            return encode(Heartbeat(cycle=self.newest, timestamp_us=int(self.now_s * 1e6), role=Role.HOST)), expected
        if kind == "actuation_command":
            return encode(ActuationCommand(
                cycle=self.newest + 1, timestamp_us=int(self.now_s * 1e6), answers_cycle=self.newest,
                **dict(zip(signals.ACTUATOR_FIELDS, signals.BASE_CALIBRATION.tolist())), mode=Mode.RL_ACTIVE)), expected
        if kind == "heartbeat":
            return encode(Heartbeat(cycle=self.newest, timestamp_us=int(self.now_s * 1e6), role=Role.MABX)), expected
        if kind == "old_cycle":
            return self._old_cycle()
        if kind == "far_jump":
            return self._far_cycle(), expected
        if kind == "late":
            return self._new_cycle(ordinary_values(rng), late=True), expected
        if kind == "extreme":
            return self._new_cycle(extreme_values(rng)), expected
        if kind == "fresh":
            return self._new_cycle(ordinary_values(rng)), expected
        raise ValueError(f"unknown kind {kind!r}")

    def renumbered(self, cycle: int) -> bytes:
        """A report of ``cycle`` of the last numbering (up to the last cycle number), with a load request."""
        return report(cycle, int(self.now_s * 1e6), {**ordinary_values(self.rng), "load_request_valid": 1,
                                                      "load_request_imep_bar": 6.0})


KINDS: dict[str, str | None] = {
    "random": ANY_REASON, "bit_flips": "bad_crc", "truncated": "bad_length", "extended": "bad_length",
    "bad_magic": "bad_magic", "bad_version": "bad_version", "unknown_type": "unknown_type",
    "bad_length_field": "bad_length", "bad_crc": "bad_crc", "non_finite": "bad_value", "bad_flags": "bad_value",
    "bad_boolean": "bad_value", "bad_role": "bad_value", "host_heartbeat": "unexpected",
    "actuation_command": "unexpected", "heartbeat": "heartbeats", "old_cycle": None,
    "far_jump": "implausible_jumps", "late": "late",
    "extreme": "accepted", "fresh": "accepted",
}
"""Each kind of input and the counter it must land in (``None``: the link's duplicate/reorder rule decides)."""


class ReceivePath:
    """The bridge's receive path, instrumented: which counter each datagram landed in, and any exception."""

    def __init__(self) -> None:
        self.link = ReceiveLink(CycleReport, Role.MABX, LINK, now_s=0.0)
        self._counters: Callable[[object], tuple[int, ...]] = operator.attrgetter(*DATAGRAM_COUNTERS)

    def feed(self, datagram: bytes, now_s: float) -> tuple[str, BaseException | None]:
        """Run ``datagram`` through the path at ``now_s``; the counter it landed in and the exception, if any."""
        before = self._counters(self.link.counters)
        error = None
        try:
            message = self.link.receive(datagram, now_s)
            if isinstance(message, CycleReport):
                for published in cycle_messages(message, STAMP):
                    if published is not None:
                        serialize_message(published)
        except Exception as problem:  # noqa: BLE001 -- an exception here is the crash this benchmark counts
            error = problem
        after = self._counters(self.link.counters)
        landed = [name for name, b, a in zip(DATAGRAM_COUNTERS, before, after) if a != b]
        return ("+".join(landed) or "nowhere"), error


def lands_where_expected(landed: str, expected: str) -> bool:
    return landed in CODEC_REASONS if expected == ANY_REASON else landed == expected


def fuzz_receive_path(config: FuzzConfig, progress: bool = True) -> dict:
    """Feed ``config.inputs`` datagrams through the bridge's receive path; what happened to each kind."""
    rng = np.random.default_rng(config.seed)
    stream, path = Stream(rng), ReceivePath()
    kinds = list(KINDS)
    made: Counter[str] = Counter()
    landed_by_kind: dict[str, Counter[str]] = {kind: Counter() for kind in [*kinds, "renumbered"]}
    misfiled: Counter[str] = Counter()
    crashes: Counter[str] = Counter()
    examples: list[dict] = []
    started = time.perf_counter()
    for i in tqdm(range(config.inputs), desc="fuzz", unit="datagram", mininterval=1.0,
                  disable=None if progress else True):
        if (left := config.inputs - 1 - i) < LINK.resync_after:   # the last numbering, up to the last cycle
            kind, datagram = "renumbered", stream.renumbered(LAST_CYCLE - left)
            expected = "implausible_jumps" if left else "accepted"
        else:   # the first is a fresh report: the link's baseline for lateness
            kind = "fresh" if i == 0 else kinds[rng.integers(len(kinds))]
            datagram, expected = stream.make(kind)
        made[kind] += 1
        landed, error = path.feed(datagram, stream.now_s)
        landed_by_kind[kind][landed] += 1
        if error is not None or not lands_where_expected(landed, expected):
            if error is not None:
                crashes[kind] += 1
            else:
                misfiled[kind] += 1
            if len(examples) < 10:
                examples.append({"kind": kind, "datagram": datagram.hex(), "expected": expected, "landed": landed,
                                 "error": None if error is None else repr(error)})
    seconds = time.perf_counter() - started
    counters = path.link.counters.as_dict()
    invalid = sum(n for kind, n in made.items() if KINDS.get(kind) in (*CODEC_REASONS, ANY_REASON, "unexpected"))
    return {
        "inputs": config.inputs, "by_kind": dict(made), "crashes": sum(crashes.values()),
        "misfiled": sum(misfiled.values()), "crashes_by_kind": dict(crashes), "misfiled_by_kind": dict(misfiled),
        "examples": examples,
        "invalid": invalid, "rejected": counters["rejected"],
        "every_input_counted": (counters["received"] == config.inputs
                                == sum(counters[name] for name in DATAGRAM_COUNTERS)),
        "newest_cycle": path.link.newest_cycle,
        "counters": counters,
        "landed_by_kind": {kind: dict(landed) for kind, landed in landed_by_kind.items()},
        "seconds": seconds, "inputs_per_s": config.inputs / seconds,
    }


def measure(config: FuzzConfig, progress: bool = True) -> dict:
    """The fuzz of ``config`` with its goals: whether every input landed where it belongs, none crashed."""
    fuzz = fuzz_receive_path(config, progress)
    return {"config": asdict(config), "goals": GOALS, "machine": machine(), "fuzz": fuzz,
            "goals_met": fuzz["crashes"] == GOALS["crashes"] and fuzz["misfiled"] == GOALS["misfiled"]
            and fuzz["every_input_counted"] and fuzz["rejected"] == fuzz["invalid"]
            and (fuzz["counters"]["resyncs"], fuzz["newest_cycle"]) == (1, LAST_CYCLE)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--inputs", type=int, default=FuzzConfig.inputs, help="datagrams (default 1,000,000)")
    parser.add_argument("--seed", type=int, default=FuzzConfig.seed, help="seed of the generator")
    parser.add_argument("--json", type=pathlib.Path, default=None, metavar="OUT.json", help="write the results here")
    args = parser.parse_args()
    result = measure(FuzzConfig(inputs=args.inputs, seed=args.seed))
    fuzz = result["fuzz"]
    print(json.dumps({key: fuzz[key] for key in ("inputs", "crashes", "misfiled", "invalid", "rejected",
                                                 "every_input_counted", "inputs_per_s")}
                     | {"implausible_jumps": fuzz["counters"]["implausible_jumps"],
                        "resyncs": fuzz["counters"]["resyncs"]}
                     | {"goals_met": result["goals_met"]}, indent=2))
    write_result(result, args.json)


if __name__ == "__main__":
    main()
