"""The wire protocol (docs/protocol.md): COBS frames with a CRC-16, typed messages.

A frame on the wire is ``COBS(raw) + b"\\x00"`` with
``raw = type u8 | seq u16 | payload | CRC-16/CCITT-FALSE u16``, all little-endian.
The message types and payload layouts come from the message table
(hil_bench/link/messages.py), as the C side's do (hil_bench/link/protogen.py generates
them). firmware/core/hil_proto.c implements the same spec; hil_bench/link/frames.json holds
golden frames that both must reproduce.
"""

from __future__ import annotations

import struct
from binascii import crc_hqx
from dataclasses import dataclass, field, fields, make_dataclass
from enum import IntEnum
from operator import attrgetter
from typing import Any

from hil_bench.link import messages as table
from hil_bench.link.messages import MAX_PAYLOAD, WIRE_TYPES
from hil_bench.link.messages import PROTOCOL_VERSION as PROTOCOL_VERSION  # re-exported

DEFAULT_BAUD = 500_000  # exact on a 16 MHz AVR; see docs/protocol.md "Timing"
DUTY_FULL_SCALE = 32767  # Q15 duty: +-32767 = +-100 % PWM (HIL_DUTY_FULL_SCALE of the core)
BITS_PER_BYTE = 10  # 8N1: start + 8 data + stop

HEADER = struct.Struct("<BH")  # type, seq
CRC = struct.Struct("<H")
HEADER_LEN = HEADER.size
CRC_LEN = CRC.size
MIN_RAW = HEADER_LEN + CRC_LEN  # 5
MAX_RAW = MIN_RAW + MAX_PAYLOAD  # 61
MAX_ENC = MAX_RAW + 1  # 62 COBS bytes between delimiters
MAX_WIRE = MAX_ENC + 1  # 63 with the delimiter
CRC_INIT = 0xFFFF
DELIMITER = b"\x00"


def crc16(data: bytes | bytearray | memoryview, crc: int = CRC_INIT) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor)."""
    return crc_hqx(data, crc)


# Message types (bit 7 set: MCU -> bench), as in the table: MsgType.SENSOR, ...
MsgType = IntEnum("MsgType", [(m.name, m.code) for m in table.MESSAGES], module=__name__)


class Flag(IntEnum):
    """Bits of Actuate.flags and Status.flags (HIL_FLAG_* in hil_core.h)."""

    BALANCING = 0x01
    SATURATED = 0x02
    TILT_CUTOFF = 0x04
    FAILSAFE = 0x08


# Controller modes by name: hil_params_t.mode and HELLO.mode (HIL_MODE_* of the core).
MODE_CODES = {"none": 0, "mpc": 1, "mpc+tdc": 2, "hmpc": 3, "hmpc+tdc": 4}


# Status.error: the most recent error the firmware saw (ErrorCode.TIMEOUT, ...).
ErrorCode = IntEnum("ErrorCode", [(e.name, e.value) for e in table.ERRORS], module=__name__)


def _message_class(spec: table.Message) -> type:
    """A frozen dataclass for one message of the table: its fields are the payload's in wire
    order (int, or float for f32); TYPE is its MsgType, FORMAT its payload's struct format."""
    attrs: list[Any] = []
    for f in spec.wire_fields():
        kind = float if WIRE_TYPES[f.wire].is_float else int
        default = () if f.default is None else (field(default=f.default),)
        attrs.append((f.name, kind, *default))
    direction = "MCU -> bench" if spec.to_bench else "Bench -> MCU"
    namespace = {
        "TYPE": MsgType[spec.name],
        "FORMAT": "<" + "".join(WIRE_TYPES[f.wire].code for f in spec.wire_fields()),
        "__doc__": f"{direction}: {spec.doc}." + (f" {spec.note}" if spec.note else ""),
    }
    cls = make_dataclass(spec.cls, attrs, namespace=namespace, frozen=True, slots=True)
    cls.__module__ = __name__  # for pickling and repr (make_dataclass's own is "types")
    return cls


# The message classes by the table's names, in its order (the names are for readers: the
# classes are built from the table, so no field is written down twice).
_CLASSES = {spec.cls: _message_class(spec) for spec in table.MESSAGES}
HelloRequest = _CLASSES["HelloRequest"]
Sensor = _CLASSES["Sensor"]
StatusRequest = _CLASSES["StatusRequest"]
Stop = _CLASSES["Stop"]
Hello = _CLASSES["Hello"]
Actuate = _CLASSES["Actuate"]
Status = _CLASSES["Status"]

Message = HelloRequest | StatusRequest | Stop | Sensor | Hello | Actuate | Status
MESSAGE_CLASSES: tuple[type[Message], ...] = tuple(_CLASSES.values())


def field_names(msg: Message | type[Message]) -> tuple[str, ...]:
    """The payload fields of a message (class), in wire order."""
    return tuple(f.name for f in fields(msg))


@dataclass(frozen=True, slots=True)
class Frame:
    """A decoded frame: the sender's sequence number and the message."""

    seq: int
    msg: Message


class _Codec:
    """Precompiled packing for one message class (the hot path of encode and decode)."""

    __slots__ = ("cls", "type", "payload", "header", "raw_len", "names", "values")

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls
        self.type = int(cls.TYPE)
        self.names = field_names(cls)
        self.payload = struct.Struct(cls.FORMAT)
        # The raw frame minus its CRC in one struct: header and payload packed together.
        self.header = struct.Struct("<BH" + cls.FORMAT[1:])
        self.raw_len = MIN_RAW + self.payload.size
        # attrgetter of two or more names returns a tuple (no message has just one field).
        assert len(self.names) != 1 and self.payload.size <= MAX_PAYLOAD
        self.values = attrgetter(*self.names) if self.names else (lambda _m: ())


_CODECS: dict[int, _Codec] = {int(c.TYPE): _Codec(c) for c in MESSAGE_CLASSES}
_BY_CLASS: dict[type, _Codec] = {c.cls: c for c in _CODECS.values()}


def payload_len(msg_type: int) -> int | None:
    """Payload length of a known type, None for an unknown one."""
    codec = _CODECS.get(msg_type)
    return None if codec is None else codec.payload.size


def wire_len(msg_type: int) -> int:
    """Bytes on the wire of one frame of this type (COBS overhead and delimiter included)."""
    codec = _CODECS[msg_type]
    return codec.raw_len + 2


def wire_time_s(n_bytes: int, baud: int) -> float:
    """Seconds n_bytes take on an 8N1 UART."""
    return n_bytes * BITS_PER_BYTE / baud


# ---- COBS ----------------------------------------------------------------------------


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode (no delimiter), canonical form; same output as hil_proto_cobs_encode()."""
    out = bytearray()
    chunks = data.split(b"\x00")
    last = len(chunks) - 1
    for i, chunk in enumerate(chunks):
        pos = 0
        # A zero-free run of 254 bytes makes a full 0xFF block, which implies no zero.
        while len(chunk) - pos >= 254:
            out.append(0xFF)
            out += chunk[pos : pos + 254]
            pos += 254
        if pos and pos == len(chunk) and i == last:
            break  # the input ends with a full block: nothing more to say
        out.append(len(chunk) - pos + 1)
        out += chunk[pos:]
    return bytes(out)


class FrameError(Exception):
    """A frame that cannot be accepted; ``kind`` is one of the ErrorEvent kinds."""

    def __init__(self, kind: str, detail: str = "") -> None:
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind = kind


def cobs_decode(enc: bytes | bytearray | memoryview) -> bytes:
    """Decode one COBS frame (without its delimiter); FrameError("framing") if malformed."""
    out = bytearray()
    i = 0
    n = len(enc)
    while i < n:
        code = enc[i]
        if code == 0:
            raise FrameError("framing", "zero byte inside a COBS frame")
        end = i + code
        if end > n:
            raise FrameError("framing", "COBS block cut short")
        out += enc[i + 1 : end]
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# ---- frames --------------------------------------------------------------------------


def encode_frame(msg: Message, seq: int) -> bytes:
    """The complete wire frame of msg with header seq (wraps at 2^16): COBS + 0x00.

    ValueError if a field does not fit its wire type.
    """
    codec = _BY_CLASS[type(msg)]
    try:
        body = codec.header.pack(codec.type, seq & 0xFFFF, *codec.values(msg))
    except struct.error as e:
        raise ValueError(f"{type(msg).__name__}: {_bad_field(codec, msg)}: {e}") from None
    raw = body + CRC.pack(crc_hqx(body, CRC_INIT))
    # Frames are far below 254 bytes, so COBS is one block per zero-separated chunk.
    return b"".join([bytes((len(c) + 1,)) + c for c in raw.split(b"\x00")]) + DELIMITER


def _bad_field(codec: _Codec, msg: Message) -> str:
    """Name the first field that struct cannot pack (only on the error path)."""
    fmt = codec.cls.FORMAT[1:]
    for name, code in zip(codec.names, fmt, strict=True):
        try:
            struct.pack("<" + code, getattr(msg, name))
        except struct.error:
            return f"field {name}={getattr(msg, name)!r}"
    return "fields"


def decode_raw(raw: bytes) -> Frame:
    """Check and parse a COBS-decoded frame; FrameError("framing"|"crc"|"unknown")."""
    n = len(raw)
    if n < MIN_RAW:
        raise FrameError("framing", f"{n} bytes, shorter than a header and CRC")
    if crc_hqx(raw[:-2], CRC_INIT) != raw[-2] | raw[-1] << 8:
        raise FrameError("crc")
    codec = _CODECS.get(raw[0])
    if codec is None:
        raise FrameError("unknown", f"type 0x{raw[0]:02x}")
    if n != codec.raw_len:
        raise FrameError("framing", f"{codec.cls.__name__} with {n - MIN_RAW} payload bytes")
    values = codec.header.unpack_from(raw)
    return Frame(values[1], codec.cls(*values[2:]))


def decode_frame(enc: bytes | bytearray | memoryview) -> Frame:
    """Decode one wire frame without (or with) its trailing delimiter."""
    if enc[-1:] == DELIMITER:
        enc = enc[:-1]
    if len(enc) > MAX_ENC:
        raise FrameError("oversize", f"{len(enc)} bytes")
    return decode_raw(cobs_decode(enc))


# ---- streaming decoder ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ErrorEvent:
    """A rejected frame: kind is "crc", "framing", "oversize" or "unknown"."""

    kind: str
    data: bytes  # the COBS bytes received (at most MAX_ENC + 1 for oversize)


@dataclass(slots=True)
class DecodeCounts:
    """Receive counters, as in the C decoder (which adds oversize to framing)."""

    frames_ok: int = 0
    crc_errors: int = 0
    framing_errors: int = 0
    oversize_errors: int = 0
    unknown_types: int = 0

    def add(self, kind: str) -> None:
        if kind == "crc":
            self.crc_errors += 1
        elif kind == "framing":
            self.framing_errors += 1
        elif kind == "oversize":
            self.oversize_errors += 1
        else:
            self.unknown_types += 1

    @property
    def errors(self) -> int:
        return self.crc_errors + self.framing_errors + self.oversize_errors + self.unknown_types


class StreamDecoder:
    """Splits a byte stream at 0x00 delimiters into Frames and ErrorEvents.

    Same outcomes as hil_proto_decoder_push() byte by byte: resync at every delimiter,
    empty frames ignored, a frame longer than MAX_ENC reported as "oversize" once and then
    discarded up to the next delimiter. Memory stays bounded whatever arrives.
    """

    def __init__(self) -> None:
        self._buf = bytearray()  # COBS bytes of the frame in progress (<= MAX_ENC)
        self._discard = False  # oversize: drop everything up to the next delimiter
        self.counts = DecodeCounts()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame | ErrorEvent]:
        """Consume data; return what it completed, in stream order."""
        out: list[Frame | ErrorEvent] = []
        parts = bytes(data).split(b"\x00")
        last = len(parts) - 1
        for i, part in enumerate(parts):
            if self._discard:
                if i < last:
                    self._discard = False  # a delimiter ends the discarded frame
                continue
            if len(self._buf) + len(part) > MAX_ENC:
                keep = MAX_ENC + 1 - len(self._buf)  # up to the byte that overflowed
                self._error(out, "oversize", bytes(self._buf) + part[:keep])
                self._buf.clear()
                self._discard = i == last  # else this part's delimiter ended it already
                continue
            if i == last:  # no delimiter yet: keep for the next feed
                self._buf += part
                break
            if self._buf:
                part = bytes(self._buf) + part
                self._buf.clear()
            if not part:
                continue  # idle delimiter
            try:
                frame = decode_raw(cobs_decode(part))
            except FrameError as e:
                self._error(out, e.kind, part)
                continue
            self.counts.frames_ok += 1
            out.append(frame)
        return out

    def _error(self, out: list[Frame | ErrorEvent], kind: str, data: bytes) -> None:
        self.counts.add(kind)
        out.append(ErrorEvent(kind, data))

    def reset(self) -> None:
        """Forget the frame in progress (counters stay)."""
        self._buf.clear()
        self._discard = False
