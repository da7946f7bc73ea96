"""The C protocol (firmware/core/hil_proto.c, host build) against the shared vectors, and
against the Python implementation on random messages and random byte streams."""

from __future__ import annotations

import ctypes as C
import json
import subprocess
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import messages, u16

from hil_bench.link import messages as table
from hil_bench.link import protocol as p
from hil_bench.paths import PROTO_VECTORS

ROOT = Path(__file__).parents[1]
LIB = ROOT / "firmware" / "build" / "host" / "libhilcore.so"
VECTORS = PROTO_VECTORS  # the one copy, package data


# ctypes mirror of hil_proto.h (checked against hil_proto_abi()): the message structs from
# the message table, as hil_proto_msgs_gen.h has them (uint8_t -> c_uint8, float -> c_float).
def _ctype(wire: str) -> Any:
    return getattr(C, "c_" + table.WIRE_TYPES[wire].ctype.removesuffix("_t"))


def _structure(name: str, members: tuple[table.Field | table.Group, ...]) -> type[C.Structure]:
    fields = [
        (f.member, _structure(f.ctype, f.fields)) if isinstance(f, table.Group)
        else (f.name, _ctype(f.wire))
        for f in members
    ]  # fmt: skip
    return type(name, (C.Structure,), {"_fields_": fields})


Counters = _structure("Counters", table.COUNTERS.fields)
# The union member of each type with a payload (its name lowercased) and its struct.
UNION_MEMBER = {p.MsgType[m.name]: m.name.lower() for m in table.MESSAGES if m.fields}
Payload = type(
    "Payload",
    (C.Union,),
    {"_fields_": [(m.name.lower(), _structure(m.cls, m.fields))
                  for m in table.MESSAGES if m.fields]},
)  # fmt: skip
SPECS = {p.MsgType[m.name]: m for m in table.MESSAGES}


class Msg(C.Structure):
    _fields_ = [("type", C.c_uint8), ("seq", C.c_uint16), ("u", Payload)]


class Decoder(C.Structure):
    _fields_ = [
        ("len", C.c_uint8),
        ("enc_len", C.c_uint8),
        ("left", C.c_uint8),
        ("code", C.c_uint8),
        ("discard", C.c_uint8),
        ("count", Counters),
        ("buf", C.c_uint8 * p.MAX_RAW),
    ]


class Abi(C.Structure):
    _fields_ = [("msg", C.c_uint16), ("decoder", C.c_uint16), ("off_u", C.c_uint16)]


RESULT = {0: None, 1: "frame", 2: "crc", 3: "framing", 4: "oversize", 5: "unknown"}


@pytest.fixture(scope="module")
def lib() -> C.CDLL:
    res = subprocess.run(
        ["make", "-s", "-C", str(ROOT / "firmware"), "host"], capture_output=True, text=True
    )
    assert res.returncode == 0, f"make -C firmware host failed:\n{res.stdout}{res.stderr}"
    lib = C.CDLL(str(LIB))
    lib.hil_proto_crc16.restype = C.c_uint16
    lib.hil_proto_crc16.argtypes = [C.c_uint16, C.c_char_p, C.c_size_t]
    lib.hil_proto_cobs_encode.restype = C.c_size_t
    lib.hil_proto_cobs_encode.argtypes = [C.c_char_p, C.c_size_t, C.c_void_p, C.c_size_t]
    lib.hil_proto_encode.restype = C.c_size_t
    lib.hil_proto_encode.argtypes = [C.POINTER(Msg), C.c_void_p, C.c_size_t]
    lib.hil_proto_payload_len.restype = C.c_int
    lib.hil_proto_payload_len.argtypes = [C.c_uint8]
    lib.hil_proto_decoder_init.argtypes = [C.POINTER(Decoder)]
    lib.hil_proto_decoder_push.restype = C.c_int
    lib.hil_proto_decoder_push.argtypes = [C.POINTER(Decoder), C.c_uint8, C.POINTER(Msg)]
    lib.hil_proto_abi.argtypes = [C.POINTER(Abi)]
    return lib


@pytest.fixture(scope="module")
def vectors() -> dict[str, Any]:
    return json.loads(VECTORS.read_text())


def _holders(struct: C.Structure, spec: table.Message) -> list[C.Structure]:
    """The C struct that holds each wire field of spec (a group's fields: its own)."""
    out: list[C.Structure] = []
    for f in spec.fields:
        if isinstance(f, table.Group):
            out += [getattr(struct, f.member)] * len(f.fields)
        else:
            out.append(struct)
    return out


def to_c(msg: p.Message, seq: int) -> Msg:
    m = Msg(type=int(msg.TYPE), seq=seq)
    member = UNION_MEMBER.get(msg.TYPE)
    if member is None:
        return m
    spec = SPECS[msg.TYPE]
    for f, holder in zip(spec.wire_fields(), _holders(getattr(m.u, member), spec), strict=True):
        setattr(holder, f.name, getattr(msg, f.name))
    return m


def from_c(m: Msg) -> p.Frame:
    cls = next(c for c in p.MESSAGE_CLASSES if int(c.TYPE) == m.type)
    member = UNION_MEMBER.get(cls.TYPE)
    values = {}
    if member is not None:
        spec = SPECS[cls.TYPE]
        holders = _holders(getattr(m.u, member), spec)
        for f, holder in zip(spec.wire_fields(), holders, strict=True):
            values[f.name] = getattr(holder, f.name)
    return p.Frame(m.seq, cls(**values))


def c_encode(lib: C.CDLL, msg: p.Message, seq: int) -> bytes:
    out = C.create_string_buffer(p.MAX_WIRE)
    n = lib.hil_proto_encode(C.byref(to_c(msg, seq)), out, p.MAX_WIRE)
    return out.raw[:n]


def c_feed(lib: C.CDLL, data: bytes, dec: Decoder | None = None) -> list[p.Frame | p.ErrorEvent]:
    """Push data one byte at a time, as the firmware does; events in the Python form."""
    if dec is None:
        dec = Decoder()
        lib.hil_proto_decoder_init(C.byref(dec))
    m = Msg()
    out: list[p.Frame | p.ErrorEvent] = []
    push, dref, mref = lib.hil_proto_decoder_push, C.byref(dec), C.byref(m)
    for b in data:
        kind = RESULT[push(dref, b, mref)]
        if kind == "frame":
            out.append(from_c(m))
        elif kind is not None:
            out.append(p.ErrorEvent(kind, b""))
        assert dec.len <= p.MAX_RAW and dec.enc_len <= p.MAX_ENC
    return out


def kinds(events: list[p.Frame | p.ErrorEvent]) -> list[object]:
    """Comparable form: frames as themselves, errors by kind."""
    return [e.kind if isinstance(e, p.ErrorEvent) else e for e in events]


# ---- vectors ---------------------------------------------------------------------------


def test_abi_matches_mirror(lib: C.CDLL) -> None:
    abi = Abi()
    lib.hil_proto_abi(C.byref(abi))
    assert (abi.msg, abi.decoder, abi.off_u) == (C.sizeof(Msg), C.sizeof(Decoder), Msg.u.offset)


def test_limits_and_types(lib: C.CDLL, vectors: dict[str, Any]) -> None:
    for t in vectors["types"].values():
        assert lib.hil_proto_payload_len(t["code"]) == t["payload_len"]
    known = {t["code"] for t in vectors["types"].values()}
    for code in set(range(256)) - known:
        assert lib.hil_proto_payload_len(code) == -1


def test_crc(lib: C.CDLL, vectors: dict[str, Any]) -> None:
    data = bytes.fromhex(vectors["crc"]["check_input"])
    assert lib.hil_proto_crc16(0xFFFF, data, len(data)) == int(vectors["crc"]["check"], 16)


def test_cobs_encode(lib: C.CDLL, vectors: dict[str, Any]) -> None:
    for case in vectors["cobs"]:
        raw, enc = bytes.fromhex(case["raw"]), bytes.fromhex(case["enc"])
        out = C.create_string_buffer(len(enc) + 8)
        n = lib.hil_proto_cobs_encode(raw, len(raw), out, len(out))
        assert out.raw[:n] == enc
        # One byte too little room: refused, not overrun.
        assert lib.hil_proto_cobs_encode(raw, len(raw), out, len(enc) - 1) == 0


def test_message_vectors(lib: C.CDLL, vectors: dict[str, Any]) -> None:
    for entry in vectors["messages"]:
        cls = next(c for c in p.MESSAGE_CLASSES if c.TYPE.name == entry["type"])
        msg, wire = cls(**entry["fields"]), bytes.fromhex(entry["wire"])
        assert c_encode(lib, msg, entry["seq"]) == wire, entry["name"]
        assert c_feed(lib, wire) == [p.Frame(entry["seq"], msg)], entry["name"]


def test_encode_refuses_small_buffer_and_unknown_type(lib: C.CDLL) -> None:
    m = to_c(p.Sensor(1, 2, 3, 4, 5, 6), 1)
    out = C.create_string_buffer(p.MAX_WIRE)
    n = lib.hil_proto_encode(C.byref(m), out, p.MAX_WIRE)
    assert n == p.wire_len(p.MsgType.SENSOR)
    assert lib.hil_proto_encode(C.byref(m), out, n - 1) == 0
    assert lib.hil_proto_encode(C.byref(Msg(type=0x7E)), out, p.MAX_WIRE) == 0


def test_stream_vectors(lib: C.CDLL, vectors: dict[str, Any]) -> None:
    by_name = {m["name"]: m for m in vectors["messages"]}
    for case in vectors["streams"]:
        dec = Decoder()
        lib.hil_proto_decoder_init(C.byref(dec))
        got = c_feed(lib, bytes.fromhex(case["wire"]), dec)
        assert len(got) == len(case["events"]), case["name"]
        for ev, want in zip(got, case["events"], strict=True):
            if want["event"] == "frame":
                entry = by_name[want["message"]]
                assert isinstance(ev, p.Frame), case["name"]
                assert c_encode(lib, ev.msg, ev.seq).hex() == entry["wire"], case["name"]
            else:
                assert isinstance(ev, p.ErrorEvent) and ev.kind == want["event"], case["name"]
        n_ok = sum(e["event"] == "frame" for e in case["events"])
        c = dec.count
        assert c.frames_ok == n_ok
        assert c.crc_errors + c.framing_errors + c.unknown_types == len(case["events"]) - n_ok


# ---- C and Python agree on anything ----------------------------------------------------



@settings(max_examples=300, deadline=None)
@given(msg=messages, seq=u16)
def test_c_and_python_encode_alike(lib: C.CDLL, msg: p.Message, seq: int) -> None:
    wire = p.encode_frame(msg, seq)
    assert c_encode(lib, msg, seq) == wire
    assert c_feed(lib, wire) == [p.Frame(seq, msg)]


# Streams of noise that looks like COBS (small codes, frequent zeros) with valid frames.
chunks = st.one_of(
    st.binary(max_size=24),
    st.lists(st.sampled_from([0, 1, 2, 3, 5, 0xFF, 0x41]), max_size=24).map(bytes),
    st.tuples(messages, u16).map(lambda t: p.encode_frame(*t)),
    st.tuples(messages, u16, st.integers(0, 200)).map(
        lambda t: p.encode_frame(t[0], t[1])[: t[2] % 30]
    ),
)


@settings(max_examples=200, deadline=None)
@given(parts=st.lists(chunks, max_size=12))
def test_c_and_python_decode_streams_alike(lib: C.CDLL, parts: list[bytes]) -> None:
    stream = b"".join(parts)
    assert kinds(c_feed(lib, stream)) == kinds(p.StreamDecoder().feed(stream))
