"""The link over real transports: a pty pair (pyserial on the device end, as against
simavr), socket:// and loop://, with a Python stand-in MCU on the far end, with and
without injected faults."""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Iterator

import pytest

from hil_bench.errors import RunError, UserError
from hil_bench.firmware import OURS, FirmwareUnderTest
from hil_bench.link import (
    PROTOCOL_VERSION,
    Actuate,
    FaultConfig,
    FaultyTransport,
    FdTransport,
    Flag,
    Hello,
    Link,
    PtyPair,
    Sensor,
    Status,
    check_hello,
    open_transport,
)
from hil_bench.link.protocol import HelloRequest, StatusRequest
from hil_bench.link.transport import Transport

HELLO = Hello(PROTOCOL_VERSION, 0x0BADC0DE, 0x5EED1234, 16_000_000, 2)


def reply(seq: int, s: Sensor) -> Actuate:
    """What the stand-in answers: a fixed function of the SENSOR, so that the bench can
    check every reply it accepts (floats chosen exact in float32)."""
    duty = max(-32767, min(32767, -8 * s.gyro))
    flags = Flag.BALANCING | (Flag.SATURATED if abs(duty) == 32767 else 0)
    return Actuate(seq, duty, -duty, flags, 1000 + s.t_us % 977, s.acc_x / 1024, s.gyro / 4, 0.5)


class StandInMcu(threading.Thread):
    """A test double of the firmware's link behaviour (not of its controller): says HELLO
    after "reset", answers HELLO_REQ, SENSOR and STATUS_REQ."""

    def __init__(self, transport: Transport) -> None:
        super().__init__(daemon=True)
        self.link = Link(transport)
        self.stopping = threading.Event()
        self.started_at = time.monotonic()

    def run(self) -> None:
        self.link.transport.write(b"\x00")  # flush line noise at the bench, as after reset
        self.link.send(HELLO)
        while not self.stopping.is_set():
            frame = self.link.recv(0.02)
            if frame is None:
                continue
            msg = frame.msg
            if isinstance(msg, Sensor):
                self.link.send(reply(frame.seq, msg))
            elif isinstance(msg, HelloRequest):
                self.link.send(HELLO)
            elif isinstance(msg, StatusRequest):
                c = self.link.decoder.counts
                uptime = int((time.monotonic() - self.started_at) * 1000)
                framing = c.framing_errors + c.oversize_errors  # one counter, as in C
                self.link.send(
                    Status(1, uptime, c.frames_ok, c.crc_errors, framing, c.unknown_types, 0)
                )

    def stop(self) -> None:
        self.stopping.set()
        self.join(2.0)


@pytest.fixture
def pty_pair() -> Iterator[PtyPair]:
    with PtyPair() as pair:
        yield pair


@pytest.fixture
def bench_and_mcu(pty_pair: PtyPair) -> Iterator[tuple[Link, StandInMcu]]:
    port = open_transport(pty_pair.device, baudrate=500_000)  # flushes input on open
    mcu = StandInMcu(pty_pair.peer)
    mcu.start()
    link = Link(port)
    yield link, mcu
    mcu.stop()
    port.close()


def sensor(k: int) -> Sensor:
    return Sensor(k * 10_000, (k * 37) % 9000 - 4500, (k * 11) % 4000 - 2000, 16384, k, -k)


def lockstep(link: Link, n: int, timeout: float) -> tuple[dict[int, Sensor], list[Actuate]]:
    """n SENSOR -> ACTUATE rounds: wait for each reply up to timeout, then go on."""
    sent: dict[int, Sensor] = {}
    got: list[Actuate] = []
    for k in range(n):
        s = sensor(k)
        seq = link.send(s)
        sent[seq] = s
        deadline = time.perf_counter() + timeout
        while (remaining := deadline - time.perf_counter()) > 0:
            frame = link.recv(remaining)
            if frame is not None and isinstance(frame.msg, Actuate):
                got.append(frame.msg)
                if frame.msg.echo_seq == seq:
                    break
    while (frame := link.recv(0.05)) is not None:  # stragglers (delayed frames)
        if isinstance(frame.msg, Actuate):
            got.append(frame.msg)
    return sent, got


def test_pty_is_raw_both_ways(pty_pair: PtyPair) -> None:
    """Every byte value passes unchanged: no echo, no CR/LF mapping, no XON/XOFF, no ^C."""
    port = open_transport(pty_pair.device)
    data = bytes(range(256)) * 4
    try:
        port.write(data)
        assert _read_exactly(pty_pair.peer, len(data)) == data
        pty_pair.peer.write(data)
        assert _read_exactly(port, len(data)) == data
        assert port.in_waiting == 0 and pty_pair.peer.in_waiting == 0  # nothing echoed
    finally:
        port.close()


def _read_exactly(t: Transport, n: int) -> bytes:
    out = b""
    deadline = time.monotonic() + 30  # returns as soon as all came: a bound for a hang
    while len(out) < n and time.monotonic() < deadline:
        out += t.read(n - len(out))
    return out


def test_handshake(bench_and_mcu: tuple[Link, StandInMcu]) -> None:
    link, _ = bench_and_mcu
    hello = link.hello()
    assert hello == HELLO
    OURS.check_hello(hello, param_hash=HELLO.param_hash, mode=2)
    with pytest.raises(UserError, match="parameter hash 0x5eed1234 differs"):
        OURS.check_hello(hello, param_hash=1, mode=2)
    with pytest.raises(UserError, match="protocol version 9"):
        check_hello(Hello(9, 0, 0, 0, 0))
    with pytest.raises(UserError, match="mode 2 .mpc.tdc., the run's is 1 .mpc.: give "
                                        "--controller mpc.tdc"):
        OURS.check_hello(hello, param_hash=HELLO.param_hash, mode=1)
    # foreign firmware: its own parameters and controller
    FirmwareUnderTest("foreign", port="x").check_hello(hello, param_hash=1, mode=0)


def test_lockstep_rounds_clean(bench_and_mcu: tuple[Link, StandInMcu]) -> None:
    link, mcu = bench_and_mcu
    link.hello()
    sent, got = lockstep(link, 500, timeout=1.0)
    assert len(got) == 500
    assert all(a == reply(a.echo_seq, sent[a.echo_seq]) for a in got)
    s = link.stats()
    assert (s.crc_errors, s.framing_errors, s.oversize_errors, s.unknown_types) == (0, 0, 0, 0)
    assert (s.seq_gaps, s.duplicates, s.late) == (0, 0, 0)
    rtt = link.report()["link"]
    assert rtt["rtt_n"] == 500 and 0 < rtt["rtt_median_ms"] < 50
    status = link.status()
    assert isinstance(status, Status)
    assert status.frames_ok == 500 + 2  # SENSORs, HELLO_REQ, STATUS_REQ
    assert status.crc_errors == status.framing_errors == 0


def test_faults_both_ways_detected_and_nothing_wrong_accepted(pty_pair: PtyPair) -> None:
    spec = "drop=0.02,corrupt=0.002,dup=0.02,delay=0.02:15,garbage=0.02:16,seed=3"
    port = open_transport(pty_pair.device, baudrate=500_000)
    faulty = FaultyTransport(port, FaultConfig.parse(spec))
    mcu = StandInMcu(pty_pair.peer)
    mcu.start()
    link = Link(faulty)
    try:
        link.hello()
        # Replies delayed 15 ms miss their 5 ms wait: they arrive during later rounds.
        sent, got = lockstep(link, 1000, timeout=0.005)
    finally:
        mcu.stop()
        port.close()
    report = link.report()
    tx, rx, stats = report["faults_tx"], report["faults_rx"], link.stats()
    # Every reply the bench accepted is exactly what the stand-in sent for that SENSOR.
    assert got and all(a == reply(a.echo_seq, sent[a.echo_seq]) for a in got)
    assert len({a.echo_seq for a in got}) == len(got)  # duplicates were filtered
    for key in ("dropped", "corrupted", "duplicated", "delayed", "garbage_bursts"):
        assert tx[key] > 0 and rx[key] > 0, key
    # Bench side: each injected garbage burst was detected, duplicates and late frames seen.
    errors = stats.crc_errors + stats.framing_errors + stats.oversize_errors
    assert errors >= rx["garbage_bursts"]
    assert stats.duplicates > 0 and stats.late > 0 and stats.seq_gaps > 0
    # MCU side: it saw errors for the garbage and corruption injected towards it.
    m = mcu.link.decoder.counts
    assert m.errors >= tx["garbage_bursts"] > 0
    assert m.frames_ok <= tx["frames"] - tx["dropped"] + tx["duplicated"]


def test_socket_transport() -> None:
    """socket://host:port, e.g. a simulator that serves its UART over TCP."""
    server = socket.create_server(("127.0.0.1", 0))
    host, port_no = server.getsockname()
    box: dict[str, object] = {}

    def serve() -> None:
        conn, _ = server.accept()
        box["conn"] = conn
        mcu = StandInMcu(FdTransport(conn.fileno(), name="tcp"))
        box["mcu"] = mcu
        mcu.start()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    port = open_transport(f"socket://{host}:{port_no}")
    t.join(2)
    link = Link(port)
    try:
        assert link.hello() == HELLO
        sent, got = lockstep(link, 50, timeout=1.0)
        assert [a.echo_seq for a in got] == sorted(sent)
    finally:
        box["mcu"].stop()  # type: ignore[attr-defined]
        port.close()
        box["conn"].close()  # type: ignore[attr-defined]
        server.close()


def test_loop_transport() -> None:
    link = Link(open_transport("loop://"))
    seq = link.send(sensor(3))
    frame = link.recv(0.5)
    assert frame is not None and frame.seq == seq and frame.msg == sensor(3)
    link.close()


def test_bad_port_is_a_user_error() -> None:
    with pytest.raises(UserError, match="/dev/does-not-exist"):
        open_transport("/dev/does-not-exist")


def test_no_hello_is_a_run_error(pty_pair: PtyPair) -> None:
    port = open_transport(pty_pair.device)
    try:
        with pytest.raises(RunError, match="no HELLO"):
            Link(port).hello(timeout=0.02, tries=2)
    finally:
        port.close()


def test_a_usb_adapters_slow_latency_timer_is_warned_about(pty_pair, tmp_path, monkeypatch,
                                                           caplog):
    """FTDI's default 16 ms latency timer would hold replies longer than a period."""
    from hil_bench.link import transport

    timer = tmp_path / os.path.basename(os.path.realpath(pty_pair.device)) / "device"
    timer.mkdir(parents=True)
    (timer / "latency_timer").write_text("16\n")
    monkeypatch.setattr(transport, "SYSFS_TTY", tmp_path)  # a stand-in for /sys/class/tty
    with caplog.at_level("WARNING", logger=transport.log.name):
        open_transport(pty_pair.device).close()
    assert "latency timer is 16 ms" in caplog.text
    (timer / "latency_timer").write_text("1\n")
    caplog.clear()
    with caplog.at_level("WARNING", logger=transport.log.name):
        open_transport(pty_pair.device).close()
    assert "latency timer" not in caplog.text
