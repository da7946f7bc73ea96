"""The message table (hil_bench/link/messages.py) against what is made from it: the
checked-in C headers (regenerating gives the same bytes), the generator on a table with a
new message (its C compiles and packs as Python's struct does), and docs/protocol.md's
message tables."""

from __future__ import annotations

import ctypes as C
import dataclasses
import re
import shutil
import struct
import subprocess
from pathlib import Path
from typing import Any

import pytest

from hil_bench.link import messages as table
from hil_bench.link import protocol as p
from hil_bench.link import protogen
from hil_bench.link.messages import Field, Group, Message

ROOT = Path(__file__).parents[1]
DOC = ROOT / "docs" / "protocol.md"


def test_checked_in_headers_are_what_the_table_generates() -> None:
    for path, text in protogen.generated().items():
        assert path.read_text() == text, f"{path.name}: run python -m hil_bench.link.protogen"


def test_check_reports_a_stale_header_and_writing_mends_it(tmp_path: Path) -> None:
    out = ["--out", str(tmp_path)]
    assert protogen.main([*out, "--check"]) == 1  # missing
    assert list(tmp_path.iterdir()) == []  # --check writes nothing
    assert protogen.main(out) == 0
    assert protogen.main([*out, "--check"]) == 0
    header = tmp_path / protogen.MSGS_HEADER
    header.write_text(header.read_text().replace("0x02u", "0x12u"))
    assert protogen.main([*out, "--check"]) == 1
    assert protogen.main(out) == 0
    assert header.read_text() == protogen.msgs_header()


def test_python_classes_are_the_table() -> None:
    for spec, cls in zip(table.MESSAGES, p.MESSAGE_CLASSES, strict=True):
        assert cls.__name__ == spec.cls and spec.code == cls.TYPE
        assert p.field_names(cls) == tuple(f.name for f in spec.wire_fields())
        assert p.payload_len(spec.code) == struct.calcsize(cls.FORMAT) == spec.payload_len
    assert {e.name: e.value for e in p.ErrorCode} == {e.name: e.value for e in table.ERRORS}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"code": 0x02}, "repeated code"),
        ({"cls": "Sensor"}, "repeated cls"),
        ({"fields": (Field("a", "u8"), Field("a", "u16"))}, "repeated field name"),
        ({"fields": (Field("a", "u64"),)}, "unknown wire types ['u64']"),
        ({"fields": tuple(Field(f"x{i}", "f32") for i in range(15))}, "payload of 60 > 56"),
    ],
)
def test_generator_refuses_a_bad_table(change: dict[str, Any], message: str) -> None:
    bad = dataclasses.replace(PROBE, **change)
    with pytest.raises(ValueError, match=re.escape(message)):
        protogen.msgs_header((*table.MESSAGES, bad))


# ---- a new message, generated and compiled ---------------------------------------------

# Every wire type, a group, odd offsets: what a change to the table could bring.
PROBE = Message(
    "PROBE",
    0x7E,
    "Probe",
    "a message only this test knows",
    (
        Field("a", "u8", "one byte"),
        Field("b", "i16", "odd offset"),
        Group("pair", "probe_pair", "two fields in a struct of their own",
              (Field("c", "u32"), Field("d", "i32")), note="A group of the probe."),
        Field("e", "u16", ""),
        Field("f", "f32", "last"),
    ),
    note="Added by tests/test_proto_gen.py.",
)  # fmt: skip
WITH_PROBE = (*table.MESSAGES, PROBE)


class Pair(C.Structure):
    _fields_ = [("c", C.c_uint32), ("d", C.c_int32)]


class Probe(C.Structure):
    _fields_ = [("a", C.c_uint8), ("b", C.c_int16), ("pair", Pair), ("e", C.c_uint16),
                ("f", C.c_float)]  # fmt: skip


class ProbeMsg(C.Structure):
    # The generated union has larger members too: room for them (checked with the ABI).
    _fields_ = [("type", C.c_uint8), ("seq", C.c_uint16), ("u", Probe), ("_pad", C.c_uint8 * 64)]


@pytest.fixture(scope="module")
def probe_lib(tmp_path_factory: pytest.TempPathFactory) -> C.CDLL:
    """hil_proto.c built against the headers generated from the table plus PROBE."""
    src = tmp_path_factory.mktemp("probe")
    for name in ("hil_proto.c", "hil_proto.h"):
        shutil.copy(ROOT / "firmware" / "core" / name, src / name)
    (src / protogen.MSGS_HEADER).write_text(protogen.msgs_header(WITH_PROBE))
    (src / protogen.PACK_HEADER).write_text(protogen.pack_header(WITH_PROBE))
    lib = src / "libprobe.so"
    warn = ["-Wall", "-Wextra", "-Werror", "-Wshadow", "-Wconversion", "-Wno-sign-conversion"]
    res = subprocess.run(["cc", "-std=c99", "-O1", "-fPIC", "-shared", *warn, "-o", str(lib),
                          str(src / "hil_proto.c")], capture_output=True, text=True)  # fmt: skip
    assert res.returncode == 0, res.stderr
    return C.CDLL(str(lib))


def test_a_new_message_compiles_and_packs_as_python_struct_does(probe_lib: C.CDLL) -> None:
    lib = probe_lib
    lib.hil_proto_payload_len.restype = C.c_int
    lib.hil_proto_payload_len.argtypes = [C.c_uint8]
    lib.hil_proto_encode.restype = C.c_size_t
    lib.hil_proto_encode.argtypes = [C.c_void_p, C.c_void_p, C.c_size_t]
    lib.hil_proto_decoder_push.restype = C.c_int
    lib.hil_proto_decoder_push.argtypes = [C.c_void_p, C.c_uint8, C.c_void_p]
    abi = (C.c_uint16 * 3)()  # hil_proto_abi_t: sizes of the msg and the decoder, offset of u
    lib.hil_proto_abi(abi)
    assert abi[2] == ProbeMsg.u.offset and abi[0] <= C.sizeof(ProbeMsg) and abi[1] <= 256

    assert lib.hil_proto_payload_len(0x7E) == PROBE.payload_len == 17
    assert PROBE.offsets() == (0, 1, 3, 7, 11, 13)
    values = (0xA5, -2, 0xDEADBEEF, -(2**31), 0xFFFF, -1.5)
    m = ProbeMsg(type=0x7E, seq=0x1234)
    m.u = Probe(values[0], values[1], Pair(values[2], values[3]), values[4], values[5])
    out = C.create_string_buffer(p.MAX_WIRE)
    n = lib.hil_proto_encode(C.byref(m), out, p.MAX_WIRE)
    # Python's reference: header and the fields in order with the struct codes of the table.
    fmt = "<BH" + "".join(table.WIRE_TYPES[f.wire].code for f in PROBE.wire_fields())
    body = struct.pack(fmt, 0x7E, 0x1234, *values)
    assert out.raw[:n] == p.cobs_encode(body + p.CRC.pack(p.crc16(body))) + b"\x00"

    dec = (C.c_uint8 * 256)()  # larger than hil_proto_decoder_t, zeroed: an idle decoder
    back = ProbeMsg()
    results = [lib.hil_proto_decoder_push(dec, b, C.byref(back)) for b in out.raw[:n]]
    assert results[-1] == 1 and set(results[:-1]) == {0}
    u = back.u
    assert (u.a, u.b, u.pair.c, u.pair.d, u.e, u.f) == values


def test_generated_text_of_a_new_message_is_clang_formatted(tmp_path: Path) -> None:
    if shutil.which("clang-format") is None:
        pytest.skip("clang-format not installed (scripts/check-c-format.sh needs it too)")
    shutil.copy(ROOT / ".clang-format", tmp_path / ".clang-format")
    for name, text in ((protogen.MSGS_HEADER, protogen.msgs_header(WITH_PROBE)),
                       (protogen.PACK_HEADER, protogen.pack_header(WITH_PROBE))):  # fmt: skip
        (tmp_path / name).write_text(text)
        res = subprocess.run(["clang-format", "--dry-run", "--Werror", name], cwd=tmp_path,
                             capture_output=True, text=True)  # fmt: skip
        assert res.returncode == 0, res.stderr


# ---- docs/protocol.md ------------------------------------------------------------------

TYPE_ROW = re.compile(
    r"^\| (\w+) \| 0x([0-9A-F]{2}) \| (bench -> MCU|MCU -> bench) \| (\d+) \| (\d+) \|$"
)
FIELD_ROW = re.compile(r"^\| (\d+) \| `(\w+)` \| (\w+) \|")


def _section_rows(doc: list[str], heading: str) -> list[tuple[int, str, str]]:
    """(offset, field, type) of the field table under the ### heading that starts so."""
    start = next(i for i, line in enumerate(doc) if line.startswith(heading))
    rows = []
    for line in doc[start + 1 :]:
        if line.startswith("#"):
            break
        if m := FIELD_ROW.match(line):
            rows.append((int(m[1]), m[2], m[3]))
    return rows


def test_protocol_doc_tables_are_the_table() -> None:
    doc = DOC.read_text().splitlines()
    types = {m[1]: m.groups()[1:] for line in doc if (m := TYPE_ROW.match(line))}
    assert list(types) == [m.name for m in table.MESSAGES], "section 3's table of types"
    for m in table.MESSAGES:
        direction = "MCU -> bench" if m.to_bench else "bench -> MCU"
        wire = p.wire_len(m.code)
        assert types[m.name] == (f"{m.code:02X}", direction, str(m.payload_len), str(wire))
        heading = f"{m.name} (0x{m.code:02X})"
        assert any(line.startswith("### ") and heading in line for line in doc), heading
        if m.fields:
            want = [(o, f.name, f.wire) for o, f in zip(m.offsets(), m.wire_fields(), strict=True)]
            assert _section_rows(doc, f"### {heading}") == want, m.name
    assert f"# Wire protocol (version {table.PROTOCOL_VERSION})" == doc[0]
    assert f"payload (0..{table.MAX_PAYLOAD} bytes)" in DOC.read_text()
