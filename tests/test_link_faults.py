"""Fault injection: the spec syntax, and what each fault does to a link (over loop://)."""

from __future__ import annotations

import time

import pytest
import serial

from hil_bench.link import (
    FaultConfig,
    FaultyTransport,
    Frame,
    Link,
    Sensor,
    encode_frame,
)

# ---- configuration ---------------------------------------------------------------------


def test_parse_full_spec() -> None:
    c = FaultConfig.parse("drop=0.01,corrupt=0.001,dup=0.01,delay=0.02:3,garbage=0.01:16,seed=1")
    assert c == FaultConfig(0.01, 0.001, 0.01, 0.02, 3.0, 0.01, 16, 1, "both")
    assert FaultConfig.parse(str(c)) == c
    assert FaultConfig.parse(" drop = 0.5 , dir=rx ") == FaultConfig(drop=0.5, direction="rx")
    assert not FaultConfig.parse("").active and not FaultConfig.parse("none").active
    assert FaultConfig.parse("delay=0.1").delay_ms == 10.0  # default: one period


def test_from_scenario_table() -> None:
    table = {"drop": 0.01, "delay": 0.02, "delay_ms": 3, "garbage": "0.01:8", "seed": 7}
    c = FaultConfig.from_dict(table)
    assert (c.drop, c.delay, c.delay_ms, c.garbage, c.garbage_max, c.seed) == (
        0.01,
        0.02,
        3.0,
        0.01,
        8,
        7,
    )
    assert FaultConfig.from_dict({"delay": "0.5:20"}).delay_ms == 20.0


@pytest.mark.parametrize(
    ("spec", "names"),
    [
        ("dorp=0.1", "'dorp'"),
        ("drop=1.5", "drop='1.5'"),
        ("drop=-0.1", "drop='-0.1'"),
        ("drop=lots", "drop='lots'"),
        ("corrupt=", "corrupt=''"),
        ("delay=0.1:-3", "delay='0.1:-3'"),
        ("delay=0.1:x", "delay='0.1:x'"),
        ("garbage=0.1:0", "garbage='0.1:0'"),
        ("garbage=2:4", "garbage='2:4'"),
        ("seed=1.5", "seed='1.5'"),
        ("dir=up", "dir='up'"),
        ("drop", "'drop'"),
        ("drop=0.1,drop=0.2", "drop given twice"),
        ("drop=0.1,,dup=0.1", "''"),
    ],
)
def test_bad_spec_names_key_and_value(spec: str, names: str) -> None:
    with pytest.raises(ValueError) as e:
        FaultConfig.parse(spec)
    msg = str(e.value)
    assert names in msg and "\n" not in msg and msg.startswith("faults: ")


def test_bad_table_values() -> None:
    with pytest.raises(ValueError, match="drop=True"):
        FaultConfig.from_dict({"drop": True})
    with pytest.raises(ValueError, match="delay_ms given twice"):
        FaultConfig.from_dict({"delay": "0.1:3", "delay_ms": 4})
    with pytest.raises(ValueError, match="unknown key 'faults'"):
        FaultConfig.from_dict({"faults": 1})
    # an integer key is an integer: a TOML float is refused, not truncated
    with pytest.raises(ValueError, match=r"seed=1\.5: seed must be an integer"):
        FaultConfig.from_dict({"seed": 1.5})
    with pytest.raises(ValueError, match=r"garbage_max=16\.5: garbage_max must be an integer"):
        FaultConfig.from_dict({"garbage": 0.1, "garbage_max": 16.5})


# ---- behaviour -------------------------------------------------------------------------


def sensor(k: int) -> Sensor:
    return Sensor(k * 10_000, k % 700 - 350, 2 * k % 900, 16384, k, -k)


def run(spec: str, n: int = 2000, clock: list[float] | None = None) -> tuple[Link, list[Frame]]:
    """Send n SENSOR frames through a faulty loop:// to the same link; return what came."""
    loop = serial.serial_for_url("loop://", timeout=0)  # non-blocking: polls stay fast
    # A fake clock (frames 1 ms apart) that still moves on its own, so timeouts expire.
    kw = {} if clock is None else {"clock": lambda: clock[0] + time.monotonic()}
    link = Link(FaultyTransport(loop, FaultConfig.parse(spec), **kw))
    got: list[Frame] = []
    for k in range(n):
        if clock is not None:
            clock[0] = k * 1e-3  # one frame per ms
        link.send(sensor(k))
        while (f := link.recv(0)) is not None:
            got.append(f)
    if clock is not None:
        clock[0] = 1e6  # release everything held
    while (f := link.recv(0.01)) is not None:
        got.append(f)
    return link, got


def counts(link: Link, direction: str = "tx") -> dict[str, int]:
    return link.report()[f"faults_{direction}"]  # type: ignore[return-value]


def test_every_fault_is_seeded() -> None:
    spec = "drop=0.05,corrupt=0.01,dup=0.05,garbage=0.05,dir=tx,seed=4"
    a, fa = run(spec, 500)
    b, fb = run(spec, 500)
    c, _ = run(spec.replace("seed=4", "seed=5"), 500)
    assert fa == fb and counts(a) == counts(b) and counts(a) != counts(c)


def test_drop_shows_as_gaps() -> None:
    link, got = run("drop=0.05,dir=tx,seed=1")
    c, s = counts(link), link.stats()
    assert 50 < c["dropped"] < 150
    assert s.frames_ok == len(got) == 2000 - c["dropped"]
    assert s.seq_gaps == c["dropped"] and s.crc_errors == s.framing_errors == 0


def test_duplicates_detected_and_not_delivered() -> None:
    link, got = run("dup=0.05,dir=tx,seed=2")
    c, s = counts(link), link.stats()
    assert c["duplicated"] > 50
    assert s.duplicates == c["duplicated"] and len(got) == 2000
    assert [f.seq for f in got] == list(range(2000))


def test_each_garbage_burst_is_one_error_and_costs_no_frame() -> None:
    link, got = run("garbage=0.05:40,dir=tx,seed=3")
    c, s = counts(link), link.stats()
    assert c["garbage_bursts"] > 50 and c["garbage_bytes"] > c["garbage_bursts"]
    assert len(got) == 2000 and s.seq_gaps == 0
    assert (
        s.crc_errors + s.framing_errors + s.oversize_errors + s.unknown_types == c["garbage_bursts"]
    )


def test_corrupt_frames_are_never_accepted() -> None:
    link, got = run("corrupt=0.01,dir=tx,seed=5")
    c, s = counts(link), link.stats()
    assert c["corrupted"] > 100
    for f in got:  # whatever got through is exactly what was sent
        assert f.msg == sensor(f.seq)
    lost = 2000 - len(got)
    # A corrupted frame is always lost; a flipped delimiter can take the next frame along.
    assert c["corrupted"] <= lost <= 2 * c["corrupted"]
    assert s.crc_errors + s.framing_errors + s.oversize_errors + s.unknown_types >= lost // 2


def test_delayed_frames_arrive_late_and_out_of_order() -> None:
    link, got = run("delay=0.05:3,dir=tx,seed=6", clock=[0.0])
    c, s = counts(link), link.stats()
    assert c["delayed"] > 50
    assert len(got) == 2000 and s.seq_gaps == 0  # nothing lost, just late
    assert [f.seq for f in got] != sorted(f.seq for f in got)
    # Late = arrived after a later frame; a delayed frame nothing overtook is not late.
    newest, overtaken = -1, 0
    for f in got:
        overtaken += f.seq < newest
        newest = max(newest, f.seq)
    assert s.late == overtaken and 0.8 * c["delayed"] <= overtaken <= c["delayed"]


def test_rx_direction_and_report() -> None:
    link, got = run("drop=0.1,dir=rx,seed=7", 500)
    r = link.report()
    assert set(r) == {"link", "faults_rx"}
    assert r["faults_rx"]["dropped"] == r["link"]["seq_gaps"] == 500 - len(got)


def test_partial_writes_are_reassembled() -> None:
    loop = serial.serial_for_url("loop://", timeout=0.001)
    t = FaultyTransport(loop, FaultConfig.parse("dup=1,dir=tx"))
    wire = encode_frame(sensor(1), 1)
    t.write(wire[:5])
    assert loop.in_waiting == 0  # held until the frame is complete
    t.write(wire[5:])
    assert loop.read(100) == wire * 2


def test_read_keeps_unrequested_bytes() -> None:
    loop = serial.serial_for_url("loop://", timeout=0.01)
    t = FaultyTransport(loop, FaultConfig.parse("drop=0,dir=rx"))
    wire = encode_frame(sensor(2), 2)
    loop.write(wire)
    assert t.read(4) + t.read(100) == wire
