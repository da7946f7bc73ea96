"""The wire protocol's messages: the one definition of their type codes and payload layouts.

docs/protocol.md is the spec; this table is what both codecs are made from.
``hil_bench.link.protocol`` builds its message classes and struct formats from it at import;
``hil_bench.link.protogen`` writes the C side from it into two checked-in headers,
firmware/core/hil_proto_msgs_gen.h (type codes, payload lengths, error codes, the message
structs) and firmware/core/hil_proto_pack_gen.h (the pack and unpack code of hil_proto.c),
so the firmware builds without Python. After any change here run

    python -m hil_bench.link.protogen

(tests/test_proto_gen.py fails until the headers match this table, and checks the tables of
docs/protocol.md against it). A payload is its fields in order, little-endian, no padding.
Any layout change bumps PROTOCOL_VERSION (a new message type need not: docs/protocol.md).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

PROTOCOL_VERSION = 1
MAX_PAYLOAD = 56  # bytes: raw frames stay <= 61, COBS frames <= 62 (one code byte)


@dataclass(frozen=True)
class WireType:
    """A field's type on the wire, by its name in docs/protocol.md."""

    name: str  # u8, i16, f32, ...
    code: str  # its struct module format character
    ctype: str  # the C type of the struct member

    @property
    def size(self) -> int:
        return struct.calcsize("<" + self.code)

    @property
    def is_float(self) -> bool:
        return self.code == "f"


WIRE_TYPES = {
    t.name: t
    for t in (
        WireType("u8", "B", "uint8_t"),
        WireType("u16", "H", "uint16_t"),
        WireType("i16", "h", "int16_t"),
        WireType("u32", "I", "uint32_t"),
        WireType("i32", "i", "int32_t"),
        WireType("f32", "f", "float"),  # IEEE-754 binary32 (avr-gcc's float)
    )
}


@dataclass(frozen=True)
class Field:
    """One payload field: its name (C member and Python attribute), wire type, comment."""

    name: str
    wire: str  # a key of WIRE_TYPES
    comment: str = ""
    default: int | None = None  # Python default: the field may be left out (added later)


@dataclass(frozen=True)
class Group:
    """Consecutive fields that the C message struct keeps in a struct of its own, named
    ``hil_proto_<ctype>_t`` (so C code can copy them at once); flat on the wire and in
    Python."""

    member: str  # the C member's name
    ctype: str
    comment: str  # of the member
    fields: tuple[Field, ...]
    note: str = ""  # of the C struct


@dataclass(frozen=True)
class Message:
    """One message type. Its C struct is ``hil_proto_<name lowercased>_t``, its union member
    in hil_proto_msg_t.u the lowercased name; a message without fields has neither."""

    name: str  # MsgType member, HIL_PROTO_<name>
    code: int  # bit 7 set: MCU -> bench
    cls: str  # Python class name
    doc: str  # a short line: the C type code's comment, the start of the Python docstring
    fields: tuple[Field | Group, ...] = ()
    note: str = ""  # a sentence more for the C struct and the Python class

    @property
    def to_bench(self) -> bool:
        return bool(self.code & 0x80)

    def wire_fields(self) -> tuple[Field, ...]:
        """The payload fields in wire order, groups flattened."""
        out: list[Field] = []
        for f in self.fields:
            out += f.fields if isinstance(f, Group) else (f,)
        return tuple(out)

    def offsets(self) -> tuple[int, ...]:
        """Each wire field's offset in the payload."""
        sizes = [WIRE_TYPES[f.wire].size for f in self.wire_fields()]
        return tuple(sum(sizes[:i]) for i in range(len(sizes)))

    @property
    def payload_len(self) -> int:
        return sum(WIRE_TYPES[f.wire].size for f in self.wire_fields())


@dataclass(frozen=True)
class Code:
    """A named value of a field (STATUS.error)."""

    name: str
    value: int
    comment: str


# The receiver's frame counters: the C decoder counts into this struct, STATUS carries it.
COUNTERS = Group(
    "rx",
    "counters",
    "the MCU's decoder's counters",
    (
        Field("frames_ok", "u32", "frames accepted"),
        Field("crc_errors", "u32", "frames with a bad CRC"),
        Field("framing_errors", "u32", "bad COBS, bad length, oversize"),
        Field("unknown_types", "u32", "frames of an unknown type"),
    ),
    note="Frame counters of one receiver; STATUS carries the MCU's. They wrap.",
)

MESSAGES: tuple[Message, ...] = (
    Message("HELLO_REQ", 0x01, "HelloRequest", "bench asks for HELLO; no payload"),
    Message(
        "SENSOR",
        0x02,
        "Sensor",
        "one sample of raw sensor values",
        (
            Field("t_us", "u32", "plant time of the sample [us], wraps after 71 min"),
            Field("gyro", "i16", "raw gyro, pitch rate, +forward [LSB]"),
            Field("acc_x", "i16", "raw accelerometer, body forward axis [LSB]"),
            Field("acc_z", "i16", "raw accelerometer, body up axis [LSB]"),
            Field("enc_l", "i32", "wheel encoder counts, left (wraps)"),
            Field("enc_r", "i32", "wheel encoder counts, right"),
        ),
        note="The sample's sequence number is the frame's header seq.",
    ),
    Message("STATUS_REQ", 0x03, "StatusRequest", "bench asks for STATUS; no payload"),
    Message("STOP", 0x04, "Stop", "bench ends the run: duty 0 now, failsafe; no payload"),
    Message(
        "HELLO",
        0x81,
        "Hello",
        "firmware identity, answers HELLO_REQ",
        (
            Field("version", "u8", "HIL_PROTO_VERSION the firmware speaks"),
            Field("build_id", "u32", "firmware build identifier (e.g. git hash prefix)"),
            Field("param_hash", "u32", "hash of the parameters built into the firmware"),
            Field("f_cpu", "u32", "CPU clock [Hz]: converts ACTUATE.cycles to time"),
            Field("mode", "u8", "controller mode, HIL_MODE_*"),
        ),
    ),
    Message(
        "ACTUATE",
        0x82,
        "Actuate",
        "the command computed from one SENSOR",
        (
            Field("echo_seq", "u16", "header seq of the SENSOR this answers"),
            Field("duty_l", "i16", "left motor duty, Q15: +-32767 = +-100 %"),
            Field("duty_r", "i16", "right motor duty, Q15"),
            Field("flags", "u8", "HIL_FLAG_* of the control step"),
            Field("cycles", "u32", "control step duration [CPU cycles]"),
            Field("pitch", "f32", "estimated pitch [rad]"),
            Field("torque", "f32", "total torque demand, both wheels [N m]"),
            Field("h_hat", "f32", "TDC estimate of the unknown dynamics [rad/s^2]"),
        ),
        note="It answers the SENSOR whose header seq is echo_seq.",
    ),
    Message(
        "STATUS",
        0x83,
        "Status",
        "counters and error code",
        (
            Field("flags", "u8", "HIL_FLAG_* of the last control step, + FAILSAFE"),
            Field("uptime_ms", "u32", "time since reset [ms]"),
            COUNTERS,
            Field("error", "u8", "the most recent error, HIL_PROTO_ERR_*"),
            Field("stack_free", "u16", "RAM never reached by the stack [bytes]", default=0),
        ),
    ),
)

# STATUS.error: the most recent error the firmware saw.
ERRORS: tuple[Code, ...] = (
    Code("NONE", 0, "no error"),
    Code("RX_OVERRUN", 1, "UART receive ring buffer overflowed"),
    Code("STEP_OVERRUN", 2, "control step took longer than the period"),
    Code("TIMEOUT", 3, "no SENSOR within the failsafe timeout"),
    Code("WATCHDOG", 4, "last reset was by the watchdog"),
    Code("PARAMS", 5, "built-in parameters failed their check"),
)
