"""The MABX UDP codec: round trips, golden bytes, and that any other input is refused with a CodecError."""

from __future__ import annotations

import dataclasses
import math
import pathlib
import struct
import zlib

import pytest
from h2df_msgs.msg import EngineCycle
from h2df_common import signals
from hypothesis import given, settings
from hypothesis import strategies as st

from h2df_mabx_bridge import codec
from h2df_mabx_bridge.codec import (ActuationCommand, CodecError, CycleReport, Heartbeat, Mode, Reason, Role, decode,
                                    encode)

PROTOCOL_DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "mabx_protocol.md"

REPORT = CycleReport(
    cycle=42, timestamp_us=3_360_000, imep_bar=6.5, nox_ppm=512.0, soot_mg_m3=0.25, mprr_bar_per_deg=4.0,
    doi_main_ms=0.375, p2m_us=1050.0, soi_main_deg=-2.0, doi_h2_ms=3.25, engine_speed_rpm=1500.0,
    h2_energy_share_pct=50.0, ca50_deg=math.nan, load_request_imep_bar=7.0,
    status_flags=EngineCycle.STATUS_RL_ACTIVE | EngineCycle.STATUS_ACTUATOR_SATURATED, safety_stop_flags=0,
    load_request_valid=1)
COMMAND = ActuationCommand(cycle=43, timestamp_us=1_000_000, answers_cycle=42, doi_main_ms=0.375, p2m_us=1050.0,
                           soi_main_deg=-2.0, doi_h2_ms=3.25, mode=Mode.RL_ACTIVE)
HEARTBEAT = Heartbeat(cycle=42, timestamp_us=1_000_000, role=Role.HOST)
MESSAGES = [REPORT, COMMAND, HEARTBEAT]

# The bytes of MESSAGES, checked by hand against docs/mabx_protocol.md: header (magic "H2MX", version 1, type,
# length, cycle, timestamp in us), payload (big-endian IEEE 754 doubles, integers), CRC-32 of all before it.
GOLDEN = {
    "CycleReport": (
        "48324d58 01 01 0085 000000000000002a 0000000000334500"
        " 401a000000000000 4080000000000000 3fd0000000000000 4010000000000000"  # 6.5 bar, 512 ppm, 0.25, 4.0
        " 3fd8000000000000 4090680000000000 c000000000000000 400a000000000000"  # 0.375 ms, 1050 us, -2 deg, 3.25 ms
        " 4097700000000000 4049000000000000 7ff8000000000000 401c000000000000"  # 1500 rpm, 50 %, NaN, 7 bar
        " 00000005 00000000 01"  # status RL_ACTIVE | ACTUATOR_SATURATED, no safety stop, load request valid
        " 4646ec5d"),
    "ActuationCommand": (
        "48324d58 01 02 0045 000000000000002b 00000000000f4240"
        " 000000000000002a 3fd8000000000000 4090680000000000 c000000000000000 400a000000000000 01"
        " 1fa9424f"),
    "Heartbeat": "48324d58 01 03 001d 000000000000002a 00000000000f4240 02 e2c7bc31",
}


def same(a, b) -> bool:
    """Messages equal field by field, NaN equal to NaN."""
    return type(a) is type(b) and all(
        x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))
        for x, y in zip(dataclasses.astuple(a), dataclasses.astuple(b)))


@pytest.mark.parametrize("message", MESSAGES, ids=lambda m: type(m).__name__)
def test_golden_bytes(message):
    datagram = encode(message)
    assert datagram == bytes.fromhex(GOLDEN[type(message).__name__])
    assert struct.unpack("!I", datagram[-4:])[0] == zlib.crc32(datagram[:-4])
    assert same(decode(datagram), message)


def test_message_fields_are_named_like_the_ros_messages():
    report_fields = [f.name for f in dataclasses.fields(CycleReport)]
    assert report_fields[2:10] == [*signals.OUTPUT_FIELDS, *signals.ACTUATOR_FIELDS]
    assert set(report_fields) - {"timestamp_us"} <= set(EngineCycle.get_fields_and_field_types())


def test_the_protocol_document_shows_the_codec_layout():
    document = PROTOCOL_DOC.read_text()
    for message_type in codec.MESSAGE_TYPES:
        assert codec.layout_markdown(message_type.cls) in document, \
            f"update the {message_type.cls.__name__} table: python -m h2df_mabx_bridge.codec"


finite = st.floats(allow_nan=False, allow_infinity=False)
cycles = st.integers(0, 2 ** 64 - 1)
timestamps = st.integers(0, 2 ** 64 - 1)


@st.composite
def cycle_reports(draw):
    valid = draw(st.booleans())
    return CycleReport(
        cycle=draw(cycles), timestamp_us=draw(timestamps),
        **{name: draw(finite) for name in (*signals.OUTPUT_FIELDS, *signals.ACTUATOR_FIELDS, "engine_speed_rpm")},
        h2_energy_share_pct=draw(finite | st.just(math.nan)), ca50_deg=draw(finite | st.just(math.nan)),
        load_request_imep_bar=draw(finite) if valid else math.nan,
        status_flags=draw(st.integers(0, 31)), safety_stop_flags=draw(st.integers(0, 3)),
        load_request_valid=int(valid))


@st.composite
def actuation_commands(draw):
    cycle = draw(st.integers(1, 2 ** 64 - 1))
    mode = draw(st.sampled_from(Mode))
    value = finite if mode == Mode.RL_ACTIVE else finite | st.just(math.nan)
    return ActuationCommand(cycle=cycle, timestamp_us=draw(timestamps), answers_cycle=draw(st.integers(0, cycle - 1)),
                            **{name: draw(value) for name in signals.ACTUATOR_FIELDS}, mode=mode)


heartbeats = st.builds(Heartbeat, cycle=cycles, timestamp_us=timestamps, role=st.sampled_from(Role))
messages = cycle_reports() | actuation_commands() | heartbeats


@given(messages)
def test_round_trip(message):
    datagram = encode(message)
    assert len(datagram) == struct.unpack_from("!H", datagram, 6)[0]
    assert same(decode(datagram), message)


@settings(max_examples=500)
@given(st.binary(max_size=300))
def test_any_bytes_decode_or_raise_codec_error(datagram):
    try:
        decode(datagram)
    except CodecError as error:
        assert isinstance(error.reason, Reason)


@settings(max_examples=300)
@given(messages, st.data())
def test_a_valid_datagram_with_flipped_bits_is_rejected(message, data):
    datagram = bytearray(encode(message))
    bits = data.draw(st.lists(st.integers(0, len(datagram) * 8 - 1), min_size=1, max_size=3, unique=True))
    for bit in bits:
        datagram[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(CodecError):
        decode(bytes(datagram))


def resigned(datagram: bytes, offset: int, value: bytes) -> bytes:
    """``datagram`` with ``value`` written at ``offset`` and a correct CRC again."""
    data = bytearray(datagram)
    data[offset:offset + len(value)] = value
    data[-4:] = struct.pack("!I", zlib.crc32(data[:-4]))
    return bytes(data)


REPORT_BYTES = encode(REPORT)
COMMAND_BYTES = encode(COMMAND)


@pytest.mark.parametrize("datagram, reason, match", [
    (b"", Reason.BAD_LENGTH, "shorter than header"),
    (REPORT_BYTES[:27], Reason.BAD_LENGTH, "shorter than header"),
    (b"H2DF" + REPORT_BYTES[4:], Reason.BAD_MAGIC, "magic"),
    (REPORT_BYTES[:4] + b"\x02" + REPORT_BYTES[5:], Reason.BAD_VERSION, "version 2"),
    (REPORT_BYTES[:5] + b"\x09" + REPORT_BYTES[6:], Reason.UNKNOWN_TYPE, "message type 9"),
    (REPORT_BYTES[:-1], Reason.BAD_LENGTH, "datagram 132 bytes, expected 133"),
    (REPORT_BYTES + b"\x00", Reason.BAD_LENGTH, "datagram 134 bytes"),
    (resigned(REPORT_BYTES, 6, b"\x00\x45"), Reason.BAD_LENGTH, "length field 69"),
    (REPORT_BYTES[:-1] + bytes([REPORT_BYTES[-1] ^ 1]), Reason.BAD_CRC, "CRC"),
    (resigned(REPORT_BYTES, 24, struct.pack("!d", math.nan)), Reason.BAD_VALUE, "imep_bar=nan"),
    (resigned(REPORT_BYTES, 96, struct.pack("!d", math.inf)), Reason.BAD_VALUE, "h2_energy_share_pct=inf"),
    (resigned(REPORT_BYTES, 112, struct.pack("!d", math.nan)), Reason.BAD_VALUE, "load_request_valid"),
    (resigned(REPORT_BYTES, 120, struct.pack("!I", 32)), Reason.BAD_VALUE, "status_flags=32"),
    (resigned(REPORT_BYTES, 124, struct.pack("!I", 4)), Reason.BAD_VALUE, "safety_stop_flags=4"),
    (resigned(REPORT_BYTES, 128, b"\x02"), Reason.BAD_VALUE, "load_request_valid=2"),
    (resigned(COMMAND_BYTES, 32, struct.pack("!d", math.nan)), Reason.BAD_VALUE, "with mode RL_ACTIVE"),
    (resigned(COMMAND_BYTES, 64, b"\x03"), Reason.BAD_VALUE, "mode=3"),
    (resigned(COMMAND_BYTES, 24, struct.pack("!Q", 43)), Reason.BAD_VALUE, "answers_cycle=43 is not before"),
])
def test_each_check_rejects_with_its_reason(datagram, reason, match):
    with pytest.raises(CodecError, match=match) as error:
        decode(datagram)
    assert error.value.reason == reason


def test_fallback_request_may_carry_nan():
    command = dataclasses.replace(COMMAND, mode=Mode.REQUEST_FALLBACK,
                                  **dict.fromkeys(signals.ACTUATOR_FIELDS, math.nan))
    assert same(decode(encode(command)), command)


@pytest.mark.parametrize("message, match", [
    (dataclasses.replace(COMMAND, doi_h2_ms=math.inf), "doi_h2_ms=inf"),
    (dataclasses.replace(COMMAND, p2m_us=math.nan), "p2m_us=nan with mode RL_ACTIVE"),
    (dataclasses.replace(COMMAND, cycle=-1), "cannot encode"),
    (dataclasses.replace(REPORT, status_flags=1 << 8), "status_flags=256"),
    (dataclasses.replace(REPORT, nox_ppm=None), "nox_ppm=None"),
    (dataclasses.replace(HEARTBEAT, role=7), "role=7"),
])
def test_encode_refuses_what_decode_would_reject(message, match):
    with pytest.raises(CodecError, match=match) as error:
        encode(message)
    assert error.value.reason == Reason.BAD_VALUE


def test_encode_refuses_other_objects():
    with pytest.raises(CodecError, match="str is not a protocol message"):
        encode("hello")


def test_flag_bits_are_those_of_engine_cycle():
    every_status = sum(getattr(EngineCycle, n) for n in dir(EngineCycle) if n.startswith("STATUS_"))
    every_stop = sum(getattr(EngineCycle, n) for n in dir(EngineCycle) if n.startswith("SAFETY_STOP_"))
    report = dataclasses.replace(REPORT, status_flags=every_status, safety_stop_flags=every_stop)
    assert same(decode(encode(report)), report)
