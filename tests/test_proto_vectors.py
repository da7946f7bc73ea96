"""The shared test vectors (hil_bench/link/frames.json) against the Python implementation.

tests/test_proto_c.py checks the same file against the C implementation. The file is
golden: regenerate it only when the spec changes, with
``.venv/bin/python tests/test_proto_vectors.py --write`` (which refuses to write if any
stream case's hand-written expected events differ from what the decoder does).
"""

from __future__ import annotations

import binascii
import json
import sys
from pathlib import Path
from typing import Any

import pytest

from hil_bench.link import protocol as p
from hil_bench.link.protocol import field_names
from hil_bench.paths import PROTO_VECTORS as VECTORS

# ---- building the file ----------------------------------------------------------------

# Messages with edge values: extremes, zeros (long COBS runs), seq wrap, exact float32s.
MESSAGES: list[tuple[str, int, p.Message]] = [
    ("hello_req", 0, p.HelloRequest()),
    ("status_req", 0xFFFF, p.StatusRequest()),
    ("hello", 1, p.Hello(1, 0xDEADBEEF, 0x12345678, 16_000_000, 2)),
    ("sensor_typical", 42, p.Sensor(420_000, -123, 512, 16384, 1000, -1000)),
    ("sensor_zero", 0, p.Sensor(0, 0, 0, 0, 0, 0)),
    (
        "sensor_extremes",
        0xFFFF,
        p.Sensor(0xFFFFFFFF, -32768, 32767, -32768, -(2**31), 2**31 - 1),
    ),
    ("actuate_typical", 42, p.Actuate(42, 16384, -16384, 0x01, 61_234, 0.015625, -12.5, 3.25)),
    ("actuate_saturated", 7, p.Actuate(6, 32767, -32767, 0x03, 0, -0.5, 150.0, -1000.0)),
    ("actuate_failsafe", 0x0100, p.Actuate(0xFFFF, 0, 0, 0x0C, 160_000, 0.0, 0.0, 0.0)),
    ("stop", 11, p.Stop()),
    ("status", 9, p.Status(0x01, 3_600_000, 360_000, 3, 2, 1, 0, 1234)),
    ("status_error", 10, p.Status(0x08, 1, 0, 0, 0xFFFFFFFF, 0, 3)),
]

# COBS examples from the literature (Cheshire & Baker; the Wikipedia table), canonical.
COBS = [
    ("", "01"),
    ("00", "0101"),
    ("0000", "010101"),
    ("001100", "01021101"),
    ("11220033", "0311220233"),
    ("11223344", "0511223344"),
    ("11000000", "0211010101"),
    (bytes(range(1, 255)).hex(), "ff" + bytes(range(1, 255)).hex()),
    ("00" + bytes(range(1, 255)).hex(), "01ff" + bytes(range(1, 255)).hex()),
    (bytes(range(1, 256)).hex(), "ff" + bytes(range(1, 255)).hex() + "02ff"),
    (bytes(range(2, 256)).hex() + "00", "ff" + bytes(range(2, 256)).hex() + "0101"),
    (bytes(range(3, 256)).hex() + "0001", "fe" + bytes(range(3, 256)).hex() + "0201"),
]


def _raw(msg: p.Message, seq: int) -> bytes:
    return p.cobs_decode(p.encode_frame(msg, seq)[:-1])


def _wire(name: str) -> bytes:
    for n, seq, msg in MESSAGES:
        if n == name:
            return p.encode_frame(msg, seq)
    raise KeyError(name)


def _frame_from_raw(body: bytes) -> bytes:
    """A wire frame around arbitrary raw bytes, with a valid CRC."""
    raw = body + p.CRC.pack(p.crc16(body))
    return p.cobs_encode(raw) + b"\x00"


def _flip(data: bytes, index: int, mask: int = 0x01) -> bytes:
    b = bytearray(data)
    b[index] ^= mask
    return bytes(b)


def _streams() -> list[tuple[str, bytes, list[dict[str, str]]]]:
    """(name, wire bytes, expected events): the expectations are written by hand."""
    s_typ, a_typ, hello = _wire("sensor_typical"), _wire("actuate_typical"), _wire("hello")

    def ok(name: str) -> dict[str, str]:
        return {"event": "frame", "message": name}

    def err(kind: str) -> dict[str, str]:
        return {"event": kind}

    # Garbage: non-zero bytes whose COBS blocks are complete, so the frame reaches the CRC.
    garbage_crc = bytes([0x04, 0x11, 0x22, 0x33, 0x03, 0x44, 0x55])
    header_only = bytes([0x02, 0x05, 0x00])  # SENSOR type, seq 5, no payload
    return [
        ("one frame", s_typ, [ok("sensor_typical")]),
        (
            "back to back",
            s_typ + a_typ + hello,
            [ok("sensor_typical"), ok("actuate_typical"), ok("hello")],
        ),
        (
            "idle delimiters are ignored",
            b"\x00\x00" + s_typ + b"\x00\x00\x00",
            [ok("sensor_typical")],
        ),
        (
            "leading delimiter flushes line noise",
            b"\x13\x37\x00" + a_typ,
            [err("framing"), ok("actuate_typical")],
        ),
        (
            "garbage with a bad CRC, then a frame",
            garbage_crc + b"\x00" + s_typ,
            [err("crc"), ok("sensor_typical")],
        ),
        ("payload bit flipped", _flip(s_typ, 8) + a_typ, [err("crc"), ok("actuate_typical")]),
        ("CRC byte flipped", _flip(a_typ, len(a_typ) - 2, 0x80), [err("crc")]),
        (
            "COBS code byte damaged: block runs past the delimiter",
            bytes([0x30]) + s_typ[1:],
            [err("framing")],
        ),
        # s_typ's COBS code bytes are at 0, 3, 7, 10, 12, 16, 17.
        (
            "truncated inside a COBS block",
            s_typ[:9] + b"\x00" + s_typ,
            [err("framing"), ok("sensor_typical")],
        ),
        ("truncated at a block boundary", s_typ[:10] + b"\x00", [err("crc")]),
        ("too short for header and CRC", bytes([0x03, 0x02, 0x05, 0x00]), [err("framing")]),
        (
            "unknown type, valid CRC",
            _frame_from_raw(bytes([0x7E, 0x01, 0x00, 0xAA])),
            [err("unknown")],
        ),
        (
            "known type, wrong payload length, valid CRC",
            _frame_from_raw(header_only),
            [err("framing")],
        ),
        (
            "HELLO_REQ with a payload byte",
            _frame_from_raw(bytes([0x01, 0x00, 0x00, 0x01])),
            [err("framing")],
        ),
        ("lost delimiter merges two frames", s_typ[:-1] + a_typ, [err("crc")]),
        (
            "oversize run, then a frame",
            b"\xff" * 70 + b"\x00" + hello,
            [err("oversize"), ok("hello")],
        ),
        ("oversize is reported once", b"\x41" * 200 + b"\x00", [err("oversize")]),
        ("oversize without a delimiter yet", b"\x41" * 63, [err("oversize")]),
        ("longest allowed frame is not oversize", b"\x41" * p.MAX_ENC + b"\x00", [err("framing")]),
        ("partial frame at the end stays pending", s_typ + a_typ[:-1], [ok("sensor_typical")]),
        (
            "partial frame completes in the next bytes",
            s_typ[:7] + s_typ[7:],
            [ok("sensor_typical")],
        ),
    ]


def build() -> dict[str, Any]:
    msgs = []
    for name, seq, msg in MESSAGES:
        msgs.append(
            {
                "name": name,
                "type": msg.TYPE.name,
                "seq": seq,
                "fields": {f: getattr(msg, f) for f in field_names(msg)},
                "raw": _raw(msg, seq).hex(),
                "wire": p.encode_frame(msg, seq).hex(),
            }
        )
    streams = []
    for name, wire, events in _streams():
        got = _events(p.StreamDecoder().feed(wire), msgs)
        if got != events:
            raise SystemExit(f"stream {name!r}: expected {events}, decoder gives {got}")
        streams.append({"name": name, "wire": wire.hex(), "events": events})
    return {
        "spec": "docs/protocol.md",
        "protocol_version": p.PROTOCOL_VERSION,
        "crc": {
            "name": "CRC-16/CCITT-FALSE",
            "poly": "0x1021",
            "init": "0xFFFF",
            "check_input": b"123456789".hex(),
            "check": "29b1",
        },
        "limits": {
            "header": p.HEADER_LEN,
            "crc": p.CRC_LEN,
            "max_payload": p.MAX_PAYLOAD,
            "max_raw": p.MAX_RAW,
            "max_enc": p.MAX_ENC,
            "max_wire": p.MAX_WIRE,
        },
        "types": {
            t.name: {"code": int(t), "payload_len": p.payload_len(t), "wire_len": p.wire_len(t)}
            for t in p.MsgType
        },
        "cobs": [{"raw": r, "enc": e} for r, e in COBS],
        "messages": msgs,
        "streams": streams,
    }


def _events(evs: list[p.Frame | p.ErrorEvent], msgs: list[dict[str, Any]]) -> list[dict]:
    """Decoder output in the file's form: frames by the name of the matching message."""
    out: list[dict] = []
    for ev in evs:
        if isinstance(ev, p.ErrorEvent):
            out.append({"event": ev.kind})
            continue
        wire = p.encode_frame(ev.msg, ev.seq).hex()
        names = [m["name"] for m in msgs if m["wire"] == wire]
        out.append({"event": "frame", "message": names[0] if names else "?"})
    return out


# ---- the tests --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vectors() -> dict[str, Any]:
    return json.loads(VECTORS.read_text())


def _message(entry: dict[str, Any]) -> p.Message:
    cls = next(c for c in p.MESSAGE_CLASSES if c.TYPE.name == entry["type"])
    return cls(**entry["fields"])


def test_file_is_current(vectors: dict[str, Any]) -> None:
    assert vectors == build(), "frames.json differs from the implementation (see module doc)"


def test_crc_check_value(vectors: dict[str, Any]) -> None:
    c = vectors["crc"]
    assert p.crc16(bytes.fromhex(c["check_input"])) == int(c["check"], 16)
    assert binascii.crc_hqx(b"123456789", 0xFFFF) == 0x29B1  # the spec's claim, standalone


def test_cobs_vectors(vectors: dict[str, Any]) -> None:
    for case in vectors["cobs"]:
        raw, enc = bytes.fromhex(case["raw"]), bytes.fromhex(case["enc"])
        assert p.cobs_encode(raw) == enc, case
        assert p.cobs_decode(enc) == raw, case


def test_message_vectors(vectors: dict[str, Any]) -> None:
    for entry in vectors["messages"]:
        msg, wire = _message(entry), bytes.fromhex(entry["wire"])
        assert p.encode_frame(msg, entry["seq"]) == wire, entry["name"]
        assert p.decode_frame(wire) == p.Frame(entry["seq"], msg), entry["name"]
        raw = bytes.fromhex(entry["raw"])
        assert p.cobs_encode(raw) + b"\x00" == wire
        assert raw[0] == vectors["types"][entry["type"]]["code"]
        assert int.from_bytes(raw[1:3], "little") == entry["seq"]
        assert p.crc16(raw[:-2]) == int.from_bytes(raw[-2:], "little")
        assert len(wire) == vectors["types"][entry["type"]]["wire_len"] <= p.MAX_WIRE


def test_stream_vectors_whole_and_byte_by_byte(vectors: dict[str, Any]) -> None:
    for case in vectors["streams"]:
        wire = bytes.fromhex(case["wire"])
        assert _events(p.StreamDecoder().feed(wire), vectors["messages"]) == case["events"]
        dec = p.StreamDecoder()
        evs: list = []
        for b in wire:  # as from a UART, one byte at a time
            evs += dec.feed(bytes([b]))
        assert _events(evs, vectors["messages"]) == case["events"], case["name"]
        kinds = [e["event"] for e in case["events"]]
        assert dec.counts.frames_ok == kinds.count("frame")
        assert dec.counts.errors == len(kinds) - kinds.count("frame")


def test_worked_example_in_spec() -> None:
    """docs/protocol.md walks through this frame byte by byte."""
    wire = p.encode_frame(p.Sensor(420_000, -123, 512, 16384, 1000, -1000), 42)
    doc = (Path(__file__).parents[1] / "docs" / "protocol.md").read_text()
    assert " ".join(f"{b:02x}" for b in wire) in doc


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: tests/test_proto_vectors.py --write")
    VECTORS.write_text(json.dumps(build(), indent=1) + "\n")
    print(f"wrote {VECTORS}")
