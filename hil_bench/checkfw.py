"""``hil-bench check-fw``: a conformance suite for any firmware that claims docs/protocol.md.

Each check sends what the protocol lets a bench send (docs/check-fw.md says what each one
sends, expects and why) and judges the answers with the bench's own codec
(hil_bench.link.protocol) and field checks (hil_bench.link.checks). The target is an ELF in
the virtual MCU, real time (the failsafe is a real-time property), or a board on a port.

The probe below reads the stream itself rather than through ``Link``: ``Link`` hides a
repeated frame (it is a duplicate), and the copy is what one check looks at.
"""

from __future__ import annotations

import contextlib
import json
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil_bench.errors import RunError, UserError
from hil_bench.firmware import foreign_elf
from hil_bench.link.checks import check_actuate, check_hello, check_status
from hil_bench.link.protocol import (
    CRC,
    DEFAULT_BAUD,
    MAX_ENC,
    Actuate,
    ErrorCode,
    ErrorEvent,
    Flag,
    Frame,
    Hello,
    HelloRequest,
    Message,
    Sensor,
    Status,
    StatusRequest,
    Stop,
    StreamDecoder,
    cobs_decode,
    cobs_encode,
    crc16,
    encode_frame,
)
from hil_bench.link.transport import Transport, open_transport, read_available
from hil_bench.paths import PROTO_VECTORS
from hil_bench.runner import stop

if TYPE_CHECKING:
    from hil_bench.plant import Plant

FAILSAFE_MS = 50  # docs/protocol.md, Timing: no valid SENSOR for 5 periods
STOP_MS = 10  # STOP's STATUS comes "at once": within a period of the request before it
PERIOD_S = 0.01  # the protocol's sample period T
ANSWER_S = 0.5  # how long an answer may take (a loaded host, a USB adapter)
BOOT_S = 3.0  # a board resets when its port opens: the bootloader waits first
OTHER_BAUDS = (1_000_000, 500_000, 250_000, 115_200)  # tried on a port that is silent
UNKNOWN_TYPE = 0x7E  # no message has it (bit 7 clear: as if from a newer bench)
PASS, FAIL, SKIP = "PASS", "FAIL", "SKIP"


@dataclass(frozen=True)
class Result:
    """One check's outcome: PASS, FAIL or SKIP, and what was seen."""

    name: str
    outcome: str
    detail: str
    seconds: float = 0.0

    def line(self) -> str:
        return f"{self.outcome} {self.name}: {self.detail}"


class Failed(Exception):
    """A check's expectation was not met; the message is the FAIL line's detail."""


class Skipped(Exception):
    """A check that cannot run here; the message says why."""


@dataclass
class Sent:
    """What the probe has sent, by how the receiver must count it (docs/protocol.md 2)."""

    ok: int = 0
    crc: int = 0
    framing: int = 0  # oversize included, as the STATUS counter does
    unknown: int = 0


class Probe:
    """The bench's end of the link for the checks: numbered frames out, every frame and
    error in, in arrival order, nothing hidden (a repeated frame included)."""

    def __init__(self, transport: Transport) -> None:
        self.transport = transport
        self.decoder = StreamDecoder()
        self.seq = 0  # the bench's counter: +1 for every frame it sends
        self.sent = Sent()
        self.frames: list[Frame] = []  # every frame received, in order
        self._pending: list[Frame | ErrorEvent] = []

    # -- out --

    def send(self, msg: Message, seq: int | None = None) -> int:
        """msg with the next seq (or ``seq``); returns the seq it went with."""
        seq = self.seq if seq is None else seq & 0xFFFF
        self.write(encode_frame(msg, seq), ok=1)
        self.seq = (seq + 1) & 0xFFFF
        return seq

    def write(self, data: bytes, ok: int = 0, crc: int = 0, framing: int = 0,
              unknown: int = 0) -> None:
        """Raw bytes, with the frames in them that the receiver must count as each kind."""
        self.transport.write(data)
        self.sent.ok += ok
        self.sent.crc += crc
        self.sent.framing += framing
        self.sent.unknown += unknown

    def next_wire(self, msg: Message) -> tuple[int, bytes]:
        """The next seq and msg's frame with it, not sent (to send twice in one write)."""
        seq = self.seq
        self.seq = (seq + 1) & 0xFFFF
        return seq, encode_frame(msg, seq)

    # -- in --

    def recv(self, timeout: float) -> Frame | ErrorEvent | None:
        deadline = time.monotonic() + timeout
        while not self._pending:
            left = deadline - time.monotonic()
            data = read_available(self.transport, max(0.0, left))
            if data:
                self._pending += self.decoder.feed(data)
            elif left <= 0:
                return None
        ev = self._pending.pop(0)
        if isinstance(ev, Frame):
            self.frames.append(ev)
        return ev

    def collect(self, done: Callable[[Frame], bool], timeout: float = ANSWER_S) -> list[Frame]:
        """Frames up to and including the first that ``done`` accepts (or all that came
        within ``timeout`` if none did: then the last is not accepted)."""
        deadline = time.monotonic() + timeout
        out: list[Frame] = []
        while (left := deadline - time.monotonic()) > 0:
            ev = self.recv(left)
            if isinstance(ev, Frame):
                out.append(ev)
                if done(ev):
                    return out
        return out

    def answer(self, cls: type, timeout: float = ANSWER_S,
               where: Callable[[Any], bool] = lambda _m: True) -> Frame | None:
        """The first frame of type cls (satisfying ``where``) within timeout."""
        got = self.collect(lambda f: isinstance(f.msg, cls) and where(f.msg), timeout)
        return got[-1] if got and isinstance(got[-1].msg, cls) and where(got[-1].msg) else None

    def drain(self) -> None:
        """Forget what has arrived so far (an earlier check's late frames)."""
        while self.recv(0.0) is not None:
            pass


@dataclass
class Counters:
    """The MCU's frame counters as the probe expects them: its first STATUS plus what the
    probe sent since (``base`` is that STATUS's counters minus what had been sent)."""

    base: dict[str, int] = field(default_factory=dict)

    KEYS = {"ok": "frames_ok", "crc": "crc_errors", "framing": "framing_errors",
            "unknown": "unknown_types"}

    def expected(self, sent: Sent) -> dict[str, int]:
        return {k: (self.base[k] + getattr(sent, k)) & 0xFFFFFFFF for k in self.KEYS}

    def seen(self, s: Status) -> dict[str, int]:
        return {k: getattr(s, name) for k, name in self.KEYS.items()}


class Suite:
    """The checks, run in order against one probe (docs/check-fw.md)."""

    def __init__(self, probe: Probe, baud: int, where: str, plant: Plant,
                 reopen: Callable[[int], Probe] | None = None, board: bool = False) -> None:
        self.p = probe
        self.baud = baud
        self.where = where
        self.plant = plant  # the vehicle the SENSORs read, driven by the answers' duties
        self.plant_answers: list[Actuate] = []  # the answers that drove it, in order
        self.reopen = reopen  # a port at another baud (boards only: a pty carries any rate)
        self.board = board
        self.counters: Counters | None = None
        self.hello: Hello | None = None
        self.boot_frames: list[Frame] = []
        self.results: list[Result] = []
        self.k = 0  # sample number for t_us

    # -- running --

    # golden-frames comes late: its SENSOR of extreme values is no vehicle's, and a
    # firmware's estimate may take a while to recover from it (ours: 4 deg off, STOP or not)
    CHECKS = (
        "hello-boot", "hello-request", "baud", "empty-frame", "oversize-frame", "bad-crc",
        "unknown-type", "repeated-sensor", "out-of-order-seq", "stop", "failsafe",
        "golden-frames", "status-counters",
    )

    def run(self, on_result: Callable[[Result], None] = lambda _r: None) -> list[Result]:
        for name in self.CHECKS:
            if stop.requested():  # Ctrl-C, SIGTERM: the checks done so far are the report
                break
            t0 = time.monotonic()
            fn = getattr(self, "check_" + name.replace("-", "_"))
            try:
                if self.hello is None and name not in ("hello-boot", "hello-request", "baud"):
                    raise Skipped(f"no HELLO at {self.baud} baud: nothing to check against")
                detail, outcome = fn(), PASS
            except Failed as e:
                detail, outcome = str(e), FAIL
            except Skipped as e:
                detail, outcome = str(e), SKIP
            except (RunError, UserError) as e:  # a field no firmware may send
                detail, outcome = str(e), FAIL
            r = Result(name, outcome, detail, time.monotonic() - t0)
            self.results.append(r)
            on_result(r)
        return self.results

    # -- helpers --

    def sensor(self) -> Sensor:
        """The plant's sensor frame now; the vehicle moves on only when it is answered."""
        f = self.plant.sense()
        self.k += 1
        return Sensor(t_us=(self.k * 10_000) & 0xFFFFFFFF, gyro=f.gyro, acc_x=f.acc_x,
                      acc_z=f.acc_z, enc_l=f.enc_l, enc_r=f.enc_r)

    def actuate_for(self, seq: int, timeout: float = ANSWER_S) -> Frame:
        """The ACTUATE answering SENSOR ``seq``; its duty drives the plant one period on."""
        f = self.p.answer(Actuate, timeout, lambda m: m.echo_seq == seq)
        if f is None:
            raise Failed(f"no ACTUATE echoing SENSOR seq {seq} within {timeout:g} s")
        check_actuate(f.msg)
        self.plant.advance(f.msg.duty_l, f.msg.duty_r)
        self.plant_answers.append(f.msg)
        return f

    def status(self) -> Status:
        """STATUS_REQ's answer (an earlier STATUS, the failsafe's own, is passed over)."""
        self.p.send(StatusRequest())
        return self.status_answer()

    def status_answer(self, uncounted: int = 0) -> Status:
        """The first STATUS that counts every frame sent so far but the last ``uncounted``
        (the ones still to come behind it in the same write)."""
        want = None if self.counters is None else \
            self.counters.expected(self.p.sent)["ok"] - uncounted
        f = self.p.answer(Status, ANSWER_S,
                          lambda m: want is None or _since(m.frames_ok, want) >= 0)
        if f is None:
            last = [x.msg for x in self.p.frames if isinstance(x.msg, Status)]
            if not last or want is None:
                raise Failed(f"no STATUS within {ANSWER_S:g} s of STATUS_REQ")
            raise Failed(f"STATUS frames_ok {last[-1].frames_ok}, {want} frames were sent "
                         "that it must count")
        check_status(f.msg)
        if self.counters is None:
            s = self.p.sent
            self.counters = Counters({"ok": f.msg.frames_ok - s.ok,
                                      "crc": f.msg.crc_errors - s.crc,
                                      "framing": f.msg.framing_errors - s.framing,
                                      "unknown": f.msg.unknown_types - s.unknown})
        return f.msg

    def stopped(self, stop_wire: bytes) -> int:
        """STATUS_REQ and STOP in one write: STOP's STATUS must say failsafe, and come at
        once (not the failsafe's own 50 ms later); the ms between the two STATUS."""
        _, req = self.p.next_wire(StatusRequest())
        self.p.write(req + stop_wire, ok=2)
        first = self.status_answer(uncounted=1)
        if first.flags & Flag.FAILSAFE:
            raise _Spoiled("the MCU was in the failsafe before STOP")
        try:
            second = self.status_answer()
        except Failed:
            raise Failed(f"no STATUS within {ANSWER_S:g} s of STOP") from None
        ms = _since(second.uptime_ms, first.uptime_ms)
        if not second.flags & Flag.FAILSAFE:
            raise Failed(f"STOP's STATUS has flags 0x{second.flags:02x}: no failsafe")
        if ms > STOP_MS:
            raise Failed(f"STOP's STATUS came {ms} ms after the STATUS_REQ's (MCU clock): "
                         "not at once (the failsafe's own, after the timeout?)")
        return ms

    def counted(self, before: Status, after: Status, **deltas: int) -> str:
        """Each counter moved by what was sent between the two STATUS (``deltas``)."""
        assert self.counters is not None
        got = {k: _since(a, b) for (k, a), b in zip(self.counters.seen(after).items(),
                                                     self.counters.seen(before).values(),
                                                     strict=True)}
        want = {k: deltas.get(k, 0) for k in Counters.KEYS}
        want["ok"] += 1  # the STATUS_REQ that asked for ``after``
        if got != want:
            diff = ", ".join(f"{Counters.KEYS[k]} +{got[k]} (expected +{want[k]})"
                             for k in Counters.KEYS if got[k] != want[k])
            raise Failed(diff)
        return ", ".join(f"{Counters.KEYS[k]} +{got[k]}" for k in Counters.KEYS if got[k])

    def answered_sensor(self) -> Frame:
        """A fresh SENSOR answered: the firmware still works after what was sent."""
        return self.actuate_for(self.p.send(self.sensor()))

    # -- the checks --

    def check_hello_boot(self) -> str:
        """The unsolicited HELLO after reset (seq 0), before anything is sent."""
        timeout = BOOT_S if self.board else 2.0
        self.boot_frames = self.p.collect(lambda f: isinstance(f.msg, Hello), timeout)
        hellos = [f for f in self.boot_frames if isinstance(f.msg, Hello)]
        if not hellos:
            seen = f"{len(self.boot_frames)} other frames" if self.boot_frames else "nothing"
            if self.board:
                raise Skipped(f"no HELLO within {timeout:g} s of opening {self.where} "
                              f"({seen}): a board that does not reset when its port opens "
                              "said HELLO before anyone listened")
            raise Failed(f"no HELLO within {timeout:g} s of reset ({seen} received)")
        f = hellos[0]
        check_hello(f.msg)
        if f.seq != 0:
            raise Failed(f"the boot HELLO has seq {f.seq}: the MCU's counter starts at 0")
        if len(self.boot_frames) > 1:
            raise Failed(f"{len(self.boot_frames) - 1} frames before the boot HELLO")
        return f"seq 0, {_hello_text(f.msg)}"

    def check_hello_request(self) -> str:
        """HELLO_REQ answered with HELLO (the bench asks again after 0.5 s, 4 times)."""
        for _ in range(4):
            self.p.send(HelloRequest())
            f = self.p.answer(Hello, ANSWER_S)
            if f is not None:
                check_hello(f.msg)
                self.hello = f.msg
                return _hello_text(f.msg)
        got = [f.msg.TYPE.name for f in self.p.frames[-8:]]
        errs = self.p.decoder.counts.errors
        raise Failed(f"no HELLO for 4 HELLO_REQ at {self.baud} baud (received: "
                     f"{', '.join(got) or 'no frame'}; {errs} undecodable)")

    def check_baud(self) -> str:
        if self.hello is not None:
            note = "" if self.board else " (a pty: the rate is the firmware's own UART setting)"
            return f"answers at {self.baud} baud, the rate given{note}"
        if self.reopen is None:
            raise Failed(f"no answer at {self.baud} baud")
        for baud in (b for b in OTHER_BAUDS if b != self.baud):
            probe = self.reopen(baud)
            probe.send(HelloRequest())
            if probe.answer(Hello, ANSWER_S) is not None:
                raise Failed(f"no answer at {self.baud} baud; it answers at {baud}: "
                             f"give --baud {baud}, or build the firmware for {self.baud}")
        raise Failed(f"no answer at {self.baud} baud, nor at "
                     f"{', '.join(str(b) for b in OTHER_BAUDS if b != self.baud)}")

    def check_golden_frames(self) -> str:
        """The bench -> MCU frames of the shared vectors, byte for byte, each answered."""
        self.p.drain()
        before = self.status()
        names = []
        for entry in golden_frames():
            wire, seq, name = bytes.fromhex(entry["wire"]), entry["seq"], entry["name"]
            names.append(name)
            try:
                self._golden(entry["type"], wire, seq)
            except Failed as e:
                raise Failed(f"{name} ({entry['wire']}): {e}") from None
        after = self.status()
        counts = self.counted(before, after, ok=len(names) + 1)  # + stopped()'s STATUS_REQ
        return f"{len(names)} frames from {PROTO_VECTORS.name} answered ({', '.join(names)}); " \
            f"{counts}"

    def _golden(self, kind: str, wire: bytes, seq: int) -> None:
        """One golden frame sent verbatim, and its answer."""
        if kind == "STOP":
            try:
                self.stopped(wire)
            except _Spoiled:  # in the failsafe already (a host stall): judge STOP's flag
                if not self.status_answer().flags & Flag.FAILSAFE:
                    raise Failed("STOP's STATUS has no failsafe flag") from None
            return
        self.p.write(wire, ok=1)
        if kind == "STATUS_REQ":
            self.status_answer()
            return
        cls = Hello if kind == "HELLO_REQ" else Actuate
        f = self.p.answer(cls, ANSWER_S, lambda m: cls is Hello or m.echo_seq == seq)
        if f is None:
            raise Failed(f"no {cls.__name__} answer within {ANSWER_S:g} s")
        _check_any(f.msg)

    def check_empty_frame(self) -> str:
        """Idle delimiters are no frame: not counted, nothing answered, nothing lost."""
        before = self.status()
        seq, wire = self.p.next_wire(self.sensor())
        self.p.write(b"\x00\x00\x00" + wire + b"\x00\x00", ok=1)
        self.actuate_for(seq)
        return "0x00 0x00 around a SENSOR: answered; " + \
            self.counted(before, self.status(), ok=1)

    def check_oversize_frame(self) -> str:
        """More than 62 bytes without a delimiter: one framing error, the next frame fine."""
        before = self.status()
        _, wire = self.p.next_wire(self.sensor())
        self.p.write(b"\x41" * (MAX_ENC + 8) + b"\x00", framing=1)
        seq, wire = self.p.next_wire(self.sensor())
        self.p.write(wire, ok=1)
        self.actuate_for(seq)
        return f"{MAX_ENC + 8} bytes, then a SENSOR: answered; " + \
            self.counted(before, self.status(), framing=1, ok=1)

    def check_bad_crc(self) -> str:
        """A SENSOR with a wrong CRC is not acted on; the next one is."""
        before = self.status()
        bad_seq, wire = self.p.next_wire(self.sensor())
        self.p.write(_with_bad_crc(wire), crc=1)
        seq, wire = self.p.next_wire(self.sensor())
        self.p.write(wire, ok=1)
        got = self.p.collect(lambda f: isinstance(f.msg, Actuate) and f.msg.echo_seq == seq)
        if any(isinstance(f.msg, Actuate) and f.msg.echo_seq == bad_seq for f in got):
            raise Failed(f"the SENSOR with a bad CRC (seq {bad_seq}) was answered")
        if not got or not isinstance(got[-1].msg, Actuate) or got[-1].msg.echo_seq != seq:
            raise Failed(f"no ACTUATE for the good SENSOR (seq {seq}) after the bad one")
        return "not answered, the next SENSOR is; " + \
            self.counted(before, self.status(), crc=1, ok=1)

    def check_unknown_type(self) -> str:
        """A valid frame of a type the firmware does not know (a newer bench): ignored."""
        before = self.status()
        body = bytes([UNKNOWN_TYPE]) + self.p.seq.to_bytes(2, "little") + b"\x01\x02\x03"
        self.p.seq = (self.p.seq + 1) & 0xFFFF
        self.p.write(cobs_encode(body + CRC.pack(crc16(body))) + b"\x00", unknown=1)
        after = self.status()
        return f"type 0x{UNKNOWN_TYPE:02x} ignored; " + self.counted(before, after, unknown=1)

    def check_repeated_sensor(self) -> str:
        """The same SENSOR twice: the same ACTUATE twice, byte for byte, one control step."""
        seq, wire = self.p.next_wire(self.sensor())
        self.p.write(wire + wire, ok=2)
        first = self.actuate_for(seq)
        second = self.p.answer(Actuate, ANSWER_S, lambda m: m.echo_seq == seq)
        if second is None:
            raise Failed(f"one ACTUATE for two SENSORs with seq {seq}: the repeat is unanswered")
        if second.seq != first.seq:
            raise Failed(f"the repeat was a new sample: ACTUATE seq {first.seq}, then "
                         f"{second.seq} (a second control step), {_diff(first.msg, second.msg)}")
        if second != first:
            raise Failed(f"the repeat's ACTUATE differs: {_diff(first.msg, second.msg)}")
        return f"SENSOR seq {seq} twice: ACTUATE seq {first.seq} twice, identical"

    def check_out_of_order_seq(self) -> str:
        """Every SENSOR whose seq differs from the last is a new sample, also an older seq
        (a reordered frame) or one after a gap (lost frames)."""
        base = self.p.seq + 100
        order = [base + 10, base + 5, base + 20]
        mcu_seqs = []
        for s in order:
            f = self.actuate_for(self.p.send(self.sensor(), seq=s))
            mcu_seqs.append(f.seq)
        self.p.seq = (base + 21) & 0xFFFF
        if len(set(mcu_seqs)) != len(mcu_seqs):
            raise Failed(f"ACTUATE header seqs {mcu_seqs}: one was a copy, not a new step")
        return f"seqs {order[0] & 0xFFFF}, {order[1] & 0xFFFF} (older), " \
            f"{order[2] & 0xFFFF} (a gap) each answered (ACTUATE seqs {mcu_seqs})"

    def check_stop(self) -> str:
        """STOP: duty 0 and the failsafe at once, answered with STATUS saying so."""
        for _ in range(3):
            self.answered_sensor()
            try:
                ms = self.stopped(self.p.next_wire(Stop())[1])
            except _Spoiled:
                continue  # a host stall let the timeout come first: try again
            if not self.status().flags & Flag.FAILSAFE:
                raise Failed("STATUS_REQ after STOP: the failsafe flag is clear again")
            return (f"STATUS with the failsafe flag {ms} ms after the STATUS_REQ sent with "
                    "STOP (MCU clock), still set on STATUS_REQ")
        raise Skipped("the MCU was in the failsafe before each of 3 STOPs (host stalls)")

    def check_failsafe(self) -> str:
        """SENSORs at 100 Hz, then none: within 50 ms (the MCU's own clock) an unsolicited
        STATUS with the failsafe flag and error 3. The MCU in the failsafe before the gap
        (a host stall) spoils a try; up to 3 are made."""
        why = ""
        for _ in range(3):
            try:
                return self._failsafe_once()
            except _Spoiled as e:
                why = str(e)
        raise Skipped(f"the host stalled past the timeout before each of 3 gaps: {why}")

    def _failsafe_once(self) -> str:
        self.p.drain()
        t = time.monotonic()
        for _ in range(20):  # a run's stream first (a stall in it changes nothing below)
            self.answered_sensor()
            t += PERIOD_S
            time.sleep(max(0.0, t - time.monotonic()))
        seq, sensor = self.p.next_wire(self.sensor())
        _, request = self.p.next_wire(StatusRequest())  # its answer's uptime dates the SENSOR
        self.p.write(sensor + request, ok=2)
        sent = time.monotonic()
        self.actuate_for(seq)
        last = self.p.answer(Status, ANSWER_S)
        if last is None:
            raise Failed("no STATUS for the STATUS_REQ behind the last SENSOR")
        if last.msg.flags & Flag.FAILSAFE:
            raise _Spoiled("the MCU was in the failsafe already")
        # the failsafe's STATUS after ``last`` (not one of a stall before the last SENSOR)
        fs = self.p.answer(Status, 1.0, lambda m: bool(m.flags & Flag.FAILSAFE)
                           and _since(m.uptime_ms, last.msg.uptime_ms) >= 0)
        wall_ms = (time.monotonic() - sent) * 1e3
        if fs is None:
            raise Failed("no STATUS with the failsafe flag within 1 s of the last SENSOR")
        ms = _since(fs.msg.uptime_ms, last.msg.uptime_ms)
        if fs.msg.error != ErrorCode.TIMEOUT:
            raise Failed(f"failsafe STATUS error {fs.msg.error}, expected {int(ErrorCode.TIMEOUT)}"
                         " (SENSOR timeout)")
        if ms > FAILSAFE_MS + 1:  # + the 1 ms tick
            raise Failed(f"failsafe {ms} ms after the last SENSOR (MCU clock), more than "
                         f"{FAILSAFE_MS}")
        if ms < FAILSAFE_MS - 2 * PERIOD_S * 1e3:
            raise Failed(f"failsafe {ms} ms after the last SENSOR (MCU clock): a run "
                         "with a late frame or two would stop")
        return f"{ms} ms after the last SENSOR by the MCU's clock (seen here {wall_ms:.0f} ms " \
            "after sending it), error 3, STATUS unsolicited"

    def check_status_counters(self) -> str:
        """Over the whole suite: every counter is what the probe sent since the first STATUS."""
        s = self.status()
        assert self.counters is not None
        want, got = self.counters.expected(self.p.sent), self.counters.seen(s)
        if want != got:
            raise Failed(", ".join(f"{Counters.KEYS[k]} {got[k]}, expected {want[k]}"
                                   for k in want if want[k] != got[k]))
        return ", ".join(f"{Counters.KEYS[k]} {got[k]}" for k in want) + \
            f" (uptime {s.uptime_ms} ms, stack_free {s.stack_free})"


class _Spoiled(Exception):
    """The host missed its own timing: the try says nothing about the firmware."""


# ---- helpers ---------------------------------------------------------------------------


def golden_frames() -> list[dict[str, Any]]:
    """The bench -> MCU messages of the shared vectors (hil_bench/link/frames.json)."""
    vectors = json.loads(PROTO_VECTORS.read_text())
    to_mcu = {name for name, t in vectors["types"].items() if not t["code"] & 0x80}
    return [m for m in vectors["messages"] if m["type"] in to_mcu]


def _check_any(m: Message) -> None:
    if isinstance(m, Hello):
        check_hello(m)
    elif isinstance(m, Actuate):
        check_actuate(m)
    elif isinstance(m, Status):
        check_status(m)


def _fields(m: Message) -> dict[str, Any]:
    return {k: getattr(m, k) for k in m.__dataclass_fields__}


def _diff(a: Message, b: Message) -> str:
    fa, fb = _fields(a), _fields(b)
    return ", ".join(f"{k} {fa[k]} then {fb[k]}" for k in fa if fa[k] != fb[k]) or "same fields"


def _since(now: int, then: int) -> int:
    """now - then of two wrapping u32 counters."""
    d = (now - then) & 0xFFFFFFFF
    return d - (1 << 32) if d >= 1 << 31 else d


def _with_bad_crc(wire: bytes) -> bytes:
    """The same frame with its CRC's low byte changed (COBS-encoded again)."""
    raw = bytearray(cobs_decode(wire[:-1]))
    raw[-2] ^= 0x5A
    return cobs_encode(bytes(raw)) + b"\x00"


def _hello_text(h: Hello) -> str:
    return (f"version {h.version}, build 0x{h.build_id:08x}, param hash 0x{h.param_hash:08x},"
            f" f_cpu {h.f_cpu:,} Hz, mode {h.mode}")


def plant_for_checks() -> Plant:
    """The vehicle the suite's SENSORs read: the bench's main scenario (paper-delay2),
    upright at rest at the start, through the plant's sensor model."""
    from hil_bench.config import load_run
    from hil_bench.plant import Plant

    return Plant(load_run("paper-delay2"))


# ---- running the suite -----------------------------------------------------------------


@contextlib.contextmanager
def _target(elf: Path | None, port: str | None, baud: int
            ) -> Iterator[tuple[Probe, Callable[[int], Probe] | None, Callable[[], None]]]:
    """A probe on the firmware, just reset: the ELF in a real-time virtual MCU reset once
    its port is open (as an Uno is when its port opens), or the board on ``port``. Also a
    way to reopen the port at another baud (boards only) and a check that the virtual MCU
    is still alive."""
    with contextlib.ExitStack() as stack:
        if elf is not None:
            from hil_bench.vmcu import VirtualMCU

            # a UART at another rate than ``baud`` stops the virtual MCU with one line
            mcu = stack.enter_context(VirtualMCU(elf, pacing="realtime", baud=baud))
            transport = open_transport(mcu.port, baud)
            stack.callback(transport.close)
            # Reset once the port is open (as opening an Uno's port does), not on the open
            # itself: pyserial flushes its input after the open, a boot HELLO with it.
            mcu.reset()
            yield Probe(transport), None, mcu.check
            return
        assert port is not None
        current = [open_transport(port, baud)]
        stack.callback(lambda: current[0].close())

        def reopen(b: int) -> Probe:
            current[0].close()
            current[0] = open_transport(port, b)
            return Probe(current[0])

        yield Probe(current[0]), reopen, lambda: None


def check_firmware(elf: str | Path | None = None, port: str | None = None,
                   baud: int = DEFAULT_BAUD,
                   on_result: Callable[[Result], None] = lambda _r: None) -> list[Result]:
    """Run the suite against ``elf`` (in the virtual MCU) or the board on ``port``; each
    result goes to ``on_result`` as it is known. UserError for a bad ELF, port or baud;
    RunError if the virtual MCU dies."""
    if (elf is None) == (port is None):
        raise UserError("check-fw: give a firmware ELF or --port DEV (one of them)")
    if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
        raise UserError(f"--baud {baud}: must be a positive number of bits per second")
    if elf is not None:
        elf = foreign_elf(elf, "check-fw").elf  # exists, readable, an ELF: else one line
    elif port is not None and "://" not in port and not Path(port).exists():
        raise UserError(f"serial port {port} does not exist")
    with open_suite(elf, port, baud) as (suite, alive):

        def report(r: Result) -> None:
            alive()  # a crashed virtual MCU is the cause of any FAIL: say that instead
            on_result(r)

        return suite.run(report)


@contextlib.contextmanager
def open_suite(elf: Path | None, port: str | None, baud: int
               ) -> Iterator[tuple[Suite, Callable[[], None]]]:
    """The suite on its target (checked arguments), and the virtual MCU's liveness check."""
    plant = plant_for_checks()
    where = str(elf) if elf is not None else str(port)
    with _target(elf, port, baud) as (probe, reopen, alive):
        yield Suite(probe, baud, where, plant, reopen, board=port is not None), alive


def counts(results: list[Result]) -> dict[str, int]:
    return {o: sum(r.outcome == o for r in results) for o in (PASS, FAIL, SKIP)}


def summary_line(results: list[Result]) -> str:
    c = counts(results)
    return (f"check-fw: {c[PASS]} passed, {c[FAIL]} failed, {c[SKIP]} skipped "
            f"({len(results)} checks)")


def junit_xml(results: list[Result], where: str, error: str | None = None) -> bytes:
    """The results as a JUnit XML report: one testcase per check, and one ``error`` more
    when the suite could not finish (the virtual MCU died: ``error`` says how)."""
    c = counts(results)
    suite = ET.Element("testsuite", name="hil-bench check-fw",
                       tests=str(len(results) + (error is not None)), failures=str(c[FAIL]),
                       errors=str(int(error is not None)), skipped=str(c[SKIP]),
                       time=f"{sum(r.seconds for r in results):.3f}")
    ET.SubElement(ET.SubElement(suite, "properties"), "property", name="firmware",
                  value=where)
    for r in results:
        case = ET.SubElement(suite, "testcase", classname="check-fw", name=r.name,
                             time=f"{r.seconds:.3f}")
        if r.outcome == FAIL:
            ET.SubElement(case, "failure", message=r.detail)
        elif r.outcome == SKIP:
            ET.SubElement(case, "skipped", message=r.detail)
        else:
            ET.SubElement(case, "system-out").text = r.detail
    if error is not None:
        case = ET.SubElement(suite, "testcase", classname="check-fw", name="target")
        ET.SubElement(case, "error", message=error)
    return ET.tostring(ET.ElementTree(suite).getroot(), encoding="utf-8", xml_declaration=True)
