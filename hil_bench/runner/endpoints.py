"""Controller endpoints: what answers the plant's sensor frames with motor commands.

Both have one shape. ``submit(k, frame)`` hands over sample k's raw sensors and returns
when (for the pacer's deadline); the plant then integrates over [t_k, t_(k+1)) while the
controller computes; ``collect(k, reply_by)`` returns the command's recorded columns (a
dict by records.COLUMNS name), or None when no answer came by ``reply_by`` (None: wait as
long as the controller needs). After a miss,
``held()`` gives what acts instead. ``CoreEndpoint`` is the host build of the C core,
in-process; ``SerialEndpoint`` is an MCU over a serial link (the virtual MCU or a board).
``Endpoint`` is that shape, as the loop, the events' schedule and the API use it.
"""

from __future__ import annotations

import dataclasses
import math
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from hil_bench.core import Core, Params, load_lib
from hil_bench.errors import RunError, UserError
from hil_bench.firmware import OURS, FirmwareUnderTest
from hil_bench.link import (
    Actuate,
    FaultConfig,
    FaultyTransport,
    Flag,
    Link,
    Sensor,
    Status,
    Stop,
    check_actuate,
    check_status,
)
from hil_bench.link.protocol import FrameError, MsgType, decode_frame, wire_len
from hil_bench.link.stats import LateReply
from hil_bench.params import params_hash
from hil_bench.plant.sensors import SensorFrame
from hil_bench.runner import stop

NAN = math.nan
LOCKSTEP_TIMEOUT_S = 2.0  # no ACTUATE for this long in lockstep: the MCU is dead
LOCKSTEP_RESEND_S = 0.1  # lockstep: send the same SENSOR again (same seq) after this long
DEAD_AFTER_S = 2.0  # real time: no ACTUATE for this long: the link is dead
LATE_OPEN = 256  # real time: misses still matched with an answer that comes late
# real time: poll for the ACTUATE without sleeping for this long from the SENSOR (a reply
# within it is read at once; a slower controller's costs no more of a spinning core)
REPLY_SPIN_S = 0.001
_STATUS_WIRE = wire_len(MsgType.STATUS)


@runtime_checkable
class Endpoint(Protocol):
    """What answers the plant: the loop, the events' schedule and the API see only this."""

    target: str  # "sil", "vmcu" or "serial"
    port: str  # names the MCU in errors ("" for the in-process core)

    def submit(self, k: int, frame: SensorFrame) -> float: ...
    def collect(self, k: int, reply_by: float | None) -> dict[str, Any] | None: ...
    def held(self) -> dict[str, Any]: ...
    # a period that passed before the bench could start it: what acts, the miss noted
    def skip(self, k: int, due: float) -> dict[str, Any]: ...
    # the last step's write and decoding time [s] (None: no link), for runner.stages
    def io_times(self) -> tuple[float, float] | None: ...
    def check_alive(self) -> None: ...  # raises RunError when the MCU is known to be gone
    def firmware_info(self) -> dict[str, Any]: ...  # firmware.json
    def start_link_event(self, index: int, faults: FaultConfig) -> None: ...
    def end_link_event(self) -> None: ...

    def finish(self, ok: bool) -> tuple[dict[str, Any], RunError | None]:
        """At the end of the run (``ok``: the link still works): the endpoint's figures
        for the summary, and an error found on the way out."""
        ...


class CoreEndpoint:
    """The controller core's host build: it answers every sample at once."""

    target = "sil"
    port = ""  # in-process: no port

    def __init__(self, params: Params) -> None:
        self.core = Core(params)
        self.params = params
        self._frame: SensorFrame | None = None

    def submit(self, k: int, frame: SensorFrame) -> float:
        """Hand over sample k; returns when (perf_counter), for the pacer's deadline."""
        self._frame = frame
        return time.perf_counter()

    def collect(self, k: int, reply_by: float | None) -> dict[str, Any]:
        assert self._frame is not None
        o = self.core.step(self._frame)
        return {
            "duty_l": o.duty[0], "duty_r": o.duty[1], "flags": o.flags,
            "est_pitch": o.pitch, "est_rate": o.pitch_rate, "est_speed": o.speed,
            "accel_des": o.accel_des, "tau_mpc": o.tau_mpc, "h_hat": o.h_hat,
            "tau_cmd": o.tau_cmd, "i_cmd": o.i_cmd, "v_cmd": o.v_cmd, "i_obs": o.i_obs,
            "fw_cycles": 0, "rtt_ms": NAN,
        }  # fmt: skip

    def held(self) -> dict[str, Any]:
        raise AssertionError("the core always answers")

    def skip(self, k: int, due: float) -> dict[str, Any]:
        """A SIL run paced to the clock whose bench stalled for a whole period: no step,
        the last command stays (the core is not stepped, so its history is the answered
        samples')."""
        o = self.core.out
        return {**_MISSED, "duty_l": o.duty[0], "duty_r": o.duty[1]}

    def io_times(self) -> None:
        return None  # in-process: no frames

    def check_alive(self) -> None:
        """In-process: alive while the bench is."""

    # A SIL run has no link: schedule.build skips its link events.
    def start_link_event(self, index: int, faults: FaultConfig) -> None:
        raise AssertionError("a SIL run has no link")

    def end_link_event(self) -> None:
        raise AssertionError("a SIL run has no link")

    def firmware_info(self) -> dict[str, Any]:
        return host_firmware(self.params)

    def finish(self, ok: bool) -> tuple[dict[str, Any], RunError | None]:
        return {}, None


def host_firmware(params: Params) -> dict[str, Any]:
    """What runs as the "firmware" of a SIL run (firmware.json): the host build of the
    controller core."""
    lib = Path(load_lib()._name)
    return {"target": "host", "library": str(lib),
            "build_id": f"0x{zlib.crc32(lib.read_bytes()):08x}",  # of the library's bytes
            "param_hash": f"0x{params_hash(params):08x}"}


@dataclasses.dataclass
class _McuEvents:
    """What the MCU said besides ACTUATE, and the endpoint's own bookkeeping of gaps."""

    failsafe_events: int = 0  # unsolicited STATUS: the MCU's failsafe engaged
    mcu_failsafe: bool = False
    missed_in_a_row: int = 0
    link_events: list[dict[str, Any]] = dataclasses.field(default_factory=list)

    def on_status(self, s: Status) -> None:
        check_status(s)
        if s.flags & Flag.FAILSAFE and not self.mcu_failsafe:
            self.failsafe_events += 1
            self.mcu_failsafe = True


class SerialEndpoint:
    """Firmware on an MCU at the other end of ``link``. ``check_alive`` raises when the MCU
    is known to be gone (the virtual MCU's process); ``port`` names it in errors."""

    def __init__(self, link: Link, port: str, target: str, period: float,
                 check_alive: Callable[[], None] | None = None,
                 faulty: FaultyTransport | None = None) -> None:
        self.link, self.port, self.target, self.period = link, port, target, period
        self._check_alive = check_alive
        self.events = _McuEvents()
        self.faulty = faulty  # the fault injector under the link, for link events
        self._base_faults = faulty.config if faulty is not None else None
        if faulty is not None:
            faulty.on_rx_frame = self._tap
        self.hello = None
        self._seq = 0
        self._sent = 0.0
        self._last = (0, 0)
        self._decode0 = 0.0  # the link's decoding time before this step's SENSOR
        # real time: the deadline misses, and the answers that came after their deadline
        self.late: list[LateReply] = []
        self._open: dict[int, LateReply] = {}  # seq -> a miss whose answer may still come
        self._late_answers: list[tuple[int, float, int]] = []  # (seq, when, cycles)
        # the virtual MCU's clock behind wall time between two times [ms] (None: a board)
        self.vmcu_behind: Callable[[float, float], float] | None = None

    def check_alive(self) -> None:
        """Raise the MCU's own death (RunError) if it is known to be gone. Before the
        handshake a user's mistake (UserError: a UART at the wrong rate) stays one; once the
        run has started it is a RunError: the rows recorded so far are kept."""
        if self._check_alive is None:
            return
        try:
            self._check_alive()
        except RunError:
            raise
        except UserError as e:
            if self.hello is None:
                raise
            raise RunError(str(e)) from None

    def handshake(self, params: Params, firmware: FirmwareUnderTest = OURS) -> None:
        """HELLO, checked as ``firmware``'s kind decides (ours: against the run's
        parameters). A board resets when its port opens (DTR) and runs its bootloader
        first: ~1-2 s, hence more tries for a board."""
        try:
            self.hello = self.link.hello(timeout=0.5, tries=8 if self.target == "serial" else 4,
                                         alive=self.check_alive)
        except (RunError, OSError) as e:
            self.check_alive()  # the MCU's own reason first: a UART at the wrong rate, ...
            raise RunError(f"{self.port}: {e}") from None
        firmware.check_hello(self.hello, param_hash=params_hash(params), mode=params.mode)

    def submit(self, k: int, frame: SensorFrame) -> float:
        msg = Sensor(t_us=int(round(k * self.period * 1e6)) & 0xFFFFFFFF, gyro=frame.gyro,
                     acc_x=frame.acc_x, acc_z=frame.acc_z, enc_l=frame.enc_l, enc_r=frame.enc_r)
        self._decode0 = self.link.decode_s
        self._seq = self.link.send(msg)
        # from when the SENSOR began to go out, as its round trip: a bench that stalls in
        # the write takes that time from its own slack, not from the MCU's period
        self._sent = self.link.sent_at
        return self._sent

    def collect(self, k: int, reply_by: float | None) -> dict[str, Any] | None:
        if reply_by is None:  # lockstep: lost frames are sent again; a repeat is answered in kind
            got = self.link.await_actuate(self._seq, self._sent + LOCKSTEP_TIMEOUT_S,
                                          self.events.on_status, LOCKSTEP_RESEND_S)
            if got is None:
                self.check_alive()
                raise RunError(f"{self.port}: no ACTUATE for sample {k} within "
                               f"{LOCKSTEP_TIMEOUT_S:g} s: the MCU stopped answering")
        else:
            got = self.link.await_actuate(self._seq, reply_by, self.events.on_status,
                                          on_late=self._on_late,
                                          spin_until=self._sent + REPLY_SPIN_S)
            if got is None:
                self._missed(k, reply_by)
            if self._late_answers:
                self._match_late()
            if got is None:
                return None
        a, rtt = got
        check_actuate(a)
        self.events.missed_in_a_row = 0
        self.events.mcu_failsafe = bool(a.flags & Flag.FAILSAFE)
        self._last = (a.duty_l, a.duty_r)
        return _actuate_columns(a, rtt * 1e3)

    # --- real time: what each deadline miss was made of --------------------------------

    def _missed(self, k: int, reply_by: float) -> None:
        miss = LateReply(k, self._seq, self._sent, reply_by, self.link.clock())
        self.late.append(miss)
        self._open[self._seq] = miss
        if len(self._open) > LATE_OPEN:  # its answer is not coming any more
            del self._open[next(iter(self._open))]

    def _on_late(self, a: Actuate, rtt: float) -> None:
        self._late_answers.append((a.echo_seq, self.link.clock(), a.cycles))

    def _match_late(self) -> None:
        """The late answers just read, each to its miss (if it is one: a resend's repeat
        answer is not)."""
        for seq, when, cycles in self._late_answers:
            miss = self._open.pop(seq, None)
            if miss is not None:
                miss.answered, miss.cycles = when, cycles
        self._late_answers.clear()

    def late_replies(self) -> list[LateReply]:
        """The run's deadline misses, with how far the virtual MCU fell behind real time
        during each one's wait (as far as it has reported)."""
        if self.vmcu_behind is not None:
            for miss in self.late:
                miss.vmcu_behind_ms = self.vmcu_behind(miss.sent, miss.reply_by)
        return self.late

    def io_times(self) -> tuple[float, float]:
        """This step's SENSOR write and the decoding of what came since [s]."""
        return self.link.write_s, self.link.decode_s - self._decode0

    def skip(self, k: int, due: float) -> dict[str, Any]:
        """Sample k's period ended (``due``) before the bench could start it: a stall of
        the bench, so no SENSOR; the held command acts and the miss is the host's (it had
        no time at all). It counts towards DEAD_AFTER_S like any period without an answer
        in time: a firmware whose every answer is late makes the bench late too, and must
        still end the run."""
        now = self.link.clock()
        self.late.append(LateReply(k, -1, now, due, now))
        return self.held()

    def held(self) -> dict[str, Any]:
        """After a miss the last command stays (zero once the MCU said it went to failsafe);
        misses for DEAD_AFTER_S in a row end the run."""
        ev = self.events
        ev.missed_in_a_row += 1
        if ev.missed_in_a_row * self.period >= DEAD_AFTER_S:
            self.check_alive()
            raise RunError(self._dead_why())
        if ev.mcu_failsafe:
            self._last = (0, 0)  # the MCU said it switched its outputs off
        return {**_MISSED, "duty_l": self._last[0], "duty_r": self._last[1]}

    def _dead_why(self) -> str:
        """Why no answer came in time for DEAD_AFTER_S: none at all, or all of them late."""
        last = self.link.last_answer
        if last is not None and self.link.clock() - last[0] < 10 * self.period:
            return (f"{self.port}: every ACTUATE for {DEAD_AFTER_S:g} s came after its "
                    f"deadline (the last {last[1] * 1e3:.2f} ms after its SENSOR, the period "
                    f"is {self.period * 1e3:g} ms): the MCU's control step and the frames do "
                    "not fit the period; run at a lower rate or a faster --baud")
        return (f"{self.port}: no ACTUATE for {DEAD_AFTER_S:g} s: the link is dead or the MCU "
                "stopped")

    # --- a scenario's link events ------------------------------------------------------

    def start_link_event(self, index: int, faults: FaultConfig) -> None:
        """The link gets ``faults`` from this sample's SENSOR on."""
        assert self.faulty is not None, "a run with link events has a fault injector"
        self.faulty.configure(faults)
        self.events.link_events.append({"index": index, "start": self.link.clock(),
                                        "end": None, "failsafe_ms": None})

    def end_link_event(self) -> None:
        assert self.faulty is not None and self._base_faults is not None
        self.faulty.configure(self._base_faults)
        self.events.link_events[-1]["end"] = self.link.clock()

    def _tap(self, frame: bytes) -> None:
        """Every frame the MCU sent, before the link's faults: when its failsafe STATUS
        comes during a link event, the failsafe engaged (and its motors went to 0)."""
        if len(frame) != _STATUS_WIRE:  # frames have fixed lengths: not a STATUS
            return
        try:
            msg = decode_frame(frame).msg
        except FrameError:
            return
        if not (isinstance(msg, Status) and msg.flags & Flag.FAILSAFE):
            return
        self.events.mcu_failsafe = True
        now, ev = self.link.clock(), self.events.link_events
        # Only during the event (and the wire time after): a STOP's STATUS is no answer.
        if ev and ev[-1]["failsafe_ms"] is None and (ev[-1]["end"] is None
                                                     or now <= ev[-1]["end"] + 2 * self.period):
            ev[-1]["failsafe_ms"] = (now - ev[-1]["start"]) * 1e3

    def firmware_info(self) -> dict[str, Any]:
        h = self.hello
        assert h is not None
        return {"build_id": f"0x{h.build_id:08x}", "param_hash": f"0x{h.param_hash:08x}",
                "protocol_version": h.version, "f_cpu": h.f_cpu, "mode": h.mode}

    def finish(self, ok: bool) -> tuple[dict[str, Any], RunError | None]:
        """STOP (when the link still works), then the link's and the MCU's report, and the
        error if the MCU's last STATUS was impossible."""
        status, error = None, None
        if ok:
            try:
                status = _stop_mcu(self.link)
            except RunError as e:
                error = e
        stats = self.link.stats()  # after STOP, so it covers the same frames as the faults
        return {
            "failsafe_events": self.events.failsafe_events,
            "resent_frames": stats.frames_resent,
            "crc_errors": stats.crc_errors,
            "framing_errors": stats.framing_errors,
            "dropped_frames": stats.seq_gaps,
            "duplicate_frames": stats.duplicates,
            "mcu_status": None if status is None else dataclasses.asdict(status),
            "faults": {k: v for k, v in self.link.report().items() if k != "link"} or None,
            "link_events": [{"index": e["index"], "failsafe_ms": e["failsafe_ms"]}
                            for e in self.events.link_events],
            "late_replies": self.late_replies(),  # summary.timing says whose each was
        }, error


# What a missed sample records besides the held duty: no answer, so no diagnostics.
_MISSED: dict[str, Any] = {
    "flags": 0, "est_pitch": NAN, "est_rate": NAN, "est_speed": NAN, "accel_des": NAN,
    "tau_mpc": NAN, "h_hat": NAN, "tau_cmd": NAN, "i_cmd": NAN, "v_cmd": NAN, "i_obs": NAN,
    "fw_cycles": 0, "rtt_ms": NAN,
}  # fmt: skip


def _actuate_columns(a: Actuate, rtt_ms: float) -> dict[str, Any]:
    """An ACTUATE's columns: it carries the duty, flags, pitch, torque, h_hat and cycles."""
    return {**_MISSED, "duty_l": a.duty_l, "duty_r": a.duty_r, "flags": a.flags,
            "est_pitch": a.pitch, "h_hat": a.h_hat, "tau_cmd": a.torque,
            "fw_cycles": a.cycles, "rtt_ms": rtt_ms}


def _stop_mcu(link: Link) -> Status | None:
    """STOP: the MCU zeroes its duty now; its STATUS answer closes the run's report. After
    a second stop signal, one STOP and no waiting for its answer."""
    try:  # what came before STOP (the failsafe's own STATUS, 50 ms after the last
        while link.recv(0.0) is not None:  # SENSOR) must not pass for STOP's answer
            pass
    except OSError:
        return None
    for _ in range(3):  # a lost frame or a stalled machine: ask again
        try:
            link.send(Stop())
            frame = None if stop.hurry() else link.recv_type(Status, 0.5)
        except OSError:
            return None
        if frame is not None:
            check_status(frame.msg)  # type: ignore[arg-type]
            return frame.msg  # type: ignore[return-value]
        if stop.hurry():
            return None
    return None
