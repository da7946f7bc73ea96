"""Property tests of the Python codec and stream decoder (hypothesis)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import messages, u16

from hil_bench.link import protocol as p


@settings(max_examples=500)
@given(msg=messages, seq=u16)
def test_decode_inverts_encode(msg: p.Message, seq: int) -> None:
    wire = p.encode_frame(msg, seq)
    assert wire[-1] == 0 and 0 not in wire[:-1]
    assert len(wire) == p.wire_len(msg.TYPE) <= p.MAX_WIRE
    assert p.decode_frame(wire) == p.Frame(seq, msg)


@given(raw=st.binary(max_size=700))
def test_cobs_roundtrip_any_bytes(raw: bytes) -> None:
    enc = p.cobs_encode(raw)
    assert 0 not in enc
    assert len(enc) <= len(raw) + len(raw) // 254 + 1
    assert p.cobs_decode(enc) == raw


# Garbage segments: anything without a zero, so that each one is exactly one bad frame
# (COBS-like small codes make the decoder get past the framing check now and then).
garbage = st.one_of(
    st.binary(min_size=1, max_size=80).map(lambda b: b.replace(b"\x00", b"\x01")),
    st.lists(st.sampled_from([1, 2, 3, 4, 0xFF, 0x81]), min_size=1, max_size=20).map(bytes),
)


@settings(max_examples=300)
@given(
    items=st.lists(st.tuples(st.lists(garbage, max_size=3), messages, u16), max_size=15),
    chunk=st.integers(1, 64),
)
def test_frames_recovered_from_garbage(
    items: list[tuple[list[bytes], p.Message, int]], chunk: int
) -> None:
    """Valid frames spliced between garbage (each ended by a 0x00): every valid frame comes
    out, in order, nothing raises, and every garbage segment is counted as one error."""
    stream = b"".join(
        b"".join(g + b"\x00" for g in gs) + p.encode_frame(m, s) for gs, m, s in items
    )
    dec = p.StreamDecoder()
    out: list[p.Frame | p.ErrorEvent] = []
    for i in range(0, len(stream), chunk):  # arbitrary read sizes
        out += dec.feed(stream[i : i + chunk])
    frames = [e for e in out if isinstance(e, p.Frame)]
    errors = [e for e in out if isinstance(e, p.ErrorEvent)]
    assert frames == [p.Frame(s, m) for _, m, s in items]
    n_garbage = sum(len(gs) for gs, _, _ in items)
    assert len(errors) == n_garbage
    assert dec.counts.errors == n_garbage and dec.counts.frames_ok == len(items)
    for e in errors:  # oversize exactly when a segment is longer than a frame can be
        assert (e.kind == "oversize") == (len(e.data) > p.MAX_ENC)


@settings(max_examples=300)
@given(stream=st.binary(max_size=600), cut=st.integers(0, 600))
def test_any_bytes_never_raise_and_all_counted(stream: bytes, cut: int) -> None:
    dec = p.StreamDecoder()
    out = dec.feed(stream[:cut]) + dec.feed(stream[cut:])
    c = dec.counts
    assert c.frames_ok + c.errors == len(out)
    assert len(dec._buf) <= p.MAX_ENC  # bounded whatever arrives
    # Same outcomes as feeding the stream in one piece.
    assert [type(e) for e in p.StreamDecoder().feed(stream)] == [type(e) for e in out]


def test_encode_names_the_bad_field() -> None:
    with pytest.raises(ValueError, match=r"Actuate: field duty_l=40000"):
        p.encode_frame(p.Actuate(1, 40000, 0, 0, 0, 0.0, 0.0, 0.0), 1)
    with pytest.raises(ValueError, match=r"Sensor: field t_us=-1"):
        p.encode_frame(p.Sensor(-1, 0, 0, 0, 0, 0), 1)


def test_seq_wraps() -> None:
    assert p.decode_frame(p.encode_frame(p.HelloRequest(), 0x1_0005)).seq == 5


def test_decode_frame_errors() -> None:
    good = p.encode_frame(p.Sensor(1, 2, 3, 4, 5, 6), 3)
    with pytest.raises(p.FrameError) as e:
        p.decode_frame(bytes([good[0]]) + bytes([good[1] ^ 1]) + good[2:])
    assert e.value.kind == "crc"
    with pytest.raises(p.FrameError) as e:
        p.decode_frame(b"\x41" * 70)
    assert e.value.kind == "oversize"
    with pytest.raises(p.FrameError) as e:
        p.decode_frame(b"\x05\x01")
    assert e.value.kind == "framing"


def test_nan_survives_bitwise() -> None:
    """NaN != NaN, so not in the round-trip property: it is carried all the same."""
    msg = p.Actuate(1, 0, 0, 0, 0, float("nan"), float("inf"), -0.0)
    back = p.decode_frame(p.encode_frame(msg, 1)).msg
    assert isinstance(back, p.Actuate)
    assert back.pitch != back.pitch and back.torque == float("inf")
