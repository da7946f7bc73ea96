"""The foreign firmware of firmware/examples/pd_fw.c (a PD balancer of our own, no code shared with
firmware/) on the bench as a team's own firmware: it speaks the protocol and balances the
vehicle in lockstep, in real time and under the pytest plugin's --hil-elf."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import serial

import hil_bench
from hil_bench.link.protocol import (
    DEFAULT_BAUD,
    Actuate,
    ErrorCode,
    Flag,
    Hello,
    HelloRequest,
    Sensor,
    Status,
    StatusRequest,
    Stop,
    StreamDecoder,
    encode_frame,
)
from hil_bench.vmcu import VirtualMCU

UPRIGHT = dict(t_us=0, gyro=0, acc_x=0, acc_z=8350, enc_l=0, enc_r=0)


class Wire:
    """Frames to and from a virtual MCU's port, with seqs of the test's choosing."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, DEFAULT_BAUD, timeout=0.05)
        self.dec = StreamDecoder()
        self.raw = bytearray()  # every byte received, for byte-for-byte comparisons
        self.pending: list = []  # frames received and not yet taken

    def send(self, msg: object, seq: int) -> None:
        self.ser.write(encode_frame(msg, seq))

    def frames(self, n: int, timeout: float = 5.0) -> list:
        """The next n frames (fails the test if they do not come within timeout)."""
        deadline = time.monotonic() + timeout
        while len(self.pending) < n and time.monotonic() < deadline:
            data = self.ser.read(64)
            self.raw += data
            self.pending += [f for f in self.dec.feed(data) if hasattr(f, "msg")]
        assert len(self.pending) >= n, f"expected {n} frames, got {self.pending}"
        out, self.pending = self.pending[:n], self.pending[n:]
        return out


@pytest.fixture
def wire(foreign_elf: Path, request: pytest.FixtureRequest):
    mode = getattr(request, "param", "lockstep")
    with VirtualMCU(foreign_elf, pacing=mode, reset_on_open=True) as mcu:  # HELLO at boot
        w = Wire(str(mcu.port))
        try:
            yield w
        finally:
            w.ser.close()


def test_it_says_hello_at_boot_and_on_request_as_a_foreign_firmware(wire):
    boot = wire.frames(1)[0]
    assert boot.seq == 0 and isinstance(boot.msg, Hello)
    wire.send(HelloRequest(), 0)
    again = wire.frames(1)[0]
    assert again.seq == 1 and again.msg == boot.msg
    assert (boot.msg.version, boot.msg.param_hash, boot.msg.mode) == (1, 0, 0)
    assert boot.msg.f_cpu == 16_000_000


def test_a_repeated_sensor_gets_a_copy_and_stop_reports_the_failsafe(wire):
    wire.frames(1)  # HELLO
    wire.send(Sensor(**UPRIGHT), 0)
    first = wire.frames(1)[0]
    assert isinstance(first.msg, Actuate) and first.msg.echo_seq == 0
    assert first.msg.flags & Flag.BALANCING
    first_bytes, copy_from = bytes(wire.raw[-30:]), len(wire.raw)  # ACTUATE: 30 wire bytes
    wire.send(Sensor(**UPRIGHT), 0)  # the same seq: a copy, no second control step
    copy = wire.frames(1)[0]
    assert copy == first and wire.raw[copy_from:copy_from + 30] == first_bytes
    wire.send(StatusRequest(), 1)
    st = wire.frames(1)[0].msg
    assert isinstance(st, Status) and st.frames_ok == 3 and not st.flags & Flag.FAILSAFE
    wire.send(Stop(), 2)
    st = wire.frames(1)[0].msg
    assert isinstance(st, Status) and st.flags & Flag.FAILSAFE and st.frames_ok == 4


def test_bad_frames_are_counted_each_as_its_kind(wire):
    import binascii
    import struct

    from hil_bench.link.protocol import cobs_encode

    wire.frames(1)  # HELLO
    unknown = bytes([0x7F]) + struct.pack("<H", 0)
    unknown += struct.pack("<H", binascii.crc_hqx(unknown, 0xFFFF))
    bad_crc = bytearray(encode_frame(HelloRequest(), 1))
    bad_crc[-2] ^= 0x01  # a CRC byte (no zero made: 0x00 is the delimiter)
    assert 0 not in bad_crc[:-1]
    wire.ser.write(b"\x00\x00" + b"\x11" * 70 + b"\x00" + bytes(bad_crc)
                   + cobs_encode(unknown) + b"\x00" + encode_frame(StatusRequest(), 2))
    st = wire.frames(1)[0].msg
    assert isinstance(st, Status)
    assert (st.frames_ok, st.crc_errors, st.framing_errors, st.unknown_types) == (1, 1, 1, 1)


@pytest.mark.parametrize("wire", ["realtime"], indirect=True)
def test_the_failsafe_fires_without_sensor_frames(wire):
    wire.frames(1)  # HELLO
    # STATUS_REQ, SENSOR, STATUS_REQ: the two uptimes bracket the SENSOR's on the MCU's clock
    wire.ser.write(encode_frame(StatusRequest(), 0) + encode_frame(Sensor(**UPRIGHT), 1)
                   + encode_frame(StatusRequest(), 2))
    before, act, after = (f.msg for f in wire.frames(3))
    assert isinstance(act, Actuate) and not after.flags & Flag.FAILSAFE
    st = wire.frames(1, timeout=10.0)[0].msg  # unsolicited
    assert isinstance(st, Status) and st.flags & Flag.FAILSAFE
    assert st.error == ErrorCode.TIMEOUT
    # 50 ms after the SENSOR (uptime in 1 ms ticks), however the host delivered the bytes
    assert st.uptime_ms - before.uptime_ms >= 50 and st.uptime_ms - after.uptime_ms <= 51, (
        before, after, st)


def test_it_balances_in_lockstep(foreign_elf, tmp_path):
    res = hil_bench.run("paper-delay2", target="vmcu", elf=foreign_elf, pacing="lockstep",
                        duration=3.0, out=tmp_path / "run")
    res.assert_ok(max_pitch_deg=3.0)
    assert res.summary["steps"] == 300
    assert res.summary["firmware"]["param_hash"] == "0x00000000"


def test_it_balances_in_real_time(foreign_elf, tmp_path):
    res = hil_bench.run("paper-delay2", target="vmcu", elf=foreign_elf, pacing="realtime",
                        duration=2.0, out=tmp_path / "run")
    s = res.summary
    assert not s["fell"] and s["completed"] and s["max_abs_pitch_deg"] < 3.0, s
    # a loaded machine may miss a deadline now and then; a firmware too slow misses most
    assert s["deadline_misses"] <= s["steps"] // 10, s


TEAM_TEST = '''
import pytest

PUSH = [{"t": 1.0, "push": {"force_n": 300.0, "duration_s": 0.1}},
        {"t": 2.0, "push": {"force_n": -300.0, "duration_s": 0.1}}]


@pytest.mark.hil_scenario("paper-delay2", duration=3.0, events=PUSH,
                          expect={"fell": False, "max_abs_pitch_deg": {"le": 3.0}})
def test_our_pd_rides_a_push(hil_run, hil_firmware):
    assert hil_firmware is not None
    res = hil_run().assert_ok(max_pitch_deg=3.0)
    assert res.summary["firmware"]["mode"] == 0
'''


def test_it_passes_a_scripted_push_under_hil_elf(foreign_elf, tmp_path):
    from test_pytest_plugin import pytest_in

    project = tmp_path / "team"
    project.mkdir()
    (project / "test_team.py").write_text(TEAM_TEST)
    res = pytest_in(project, "--hil-elf", str(foreign_elf))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 passed" in res.stdout
