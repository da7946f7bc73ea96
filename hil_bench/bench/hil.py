"""Hardware-in-the-loop runs: the Python plant at the sample rate, the firmware over a serial
link (the virtual MCU or a board), in real time or in lockstep.

Per sample k (DESIGN.md section 7): wait for the deadline t_k (real time: sleep to 1 ms
before, then spin), take the sensors, send SENSOR k, integrate the plant over
[t_k, t_(k+1)) while the MCU computes, then wait for ACTUATE k: until t_(k+1) in real time
(a late reply is a deadline miss: the last command is held; if the bench itself started
the step late, the MCU still gets one full period from the SENSOR), without limit but a
dead-MCU timeout in lockstep. The command then joins the plant's delay line, so it acts from
t_(k+1+d) as in SIL.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import serial

from hil_bench.config import RunConfig
from hil_bench.core import params_for_run, params_hash
from hil_bench.errors import RunError, UserError
from hil_bench.link import (
    Actuate,
    FaultConfig,
    FaultyTransport,
    Flag,
    Link,
    Sensor,
    Status,
    Stop,
    check_hello,
)
from hil_bench.link.protocol import DEFAULT_BAUD, MsgType, encode_frame, wire_len
from hil_bench.plant import Plant
from hil_bench.records import ARRAYS_FILE, SUMMARY_FILE, ArrayRecorder, write_json
from hil_bench.scenario_io import write_resolved
from hil_bench.sil import summarize

LOCKSTEP_TIMEOUT_S = 2.0  # no ACTUATE for this long in lockstep: the MCU is dead
LOCKSTEP_RESEND_S = 0.1  # lockstep: send the same SENSOR again (same seq) after this long
DEAD_AFTER_S = 2.0  # real time: no ACTUATE for this long: the link is dead
SPIN_S = 0.001  # sleep to this long before a deadline, then spin
FLUSH_EVERY = 25  # samples between hand-overs to the rerun recorder (it batches further)
STATUS_EVERY_S = 0.5


@dataclass
class HilOptions:
    port: str  # the serial port (the virtual MCU's pty or a board)
    target: str  # "vmcu" or "serial"
    mode: str = "realtime"  # or "lockstep"
    baud: int = DEFAULT_BAUD
    rate_hz: float = 100.0
    faults: FaultConfig | None = None
    status_line: bool = True
    rerun: bool = True
    live_url: str | None = None  # also stream the recording to this rerun viewer


class _StopFlag:
    """SIGINT/SIGTERM end the run at the next sample instead of killing it mid-write."""

    def __init__(self) -> None:
        self.stop = False
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.stop = True
        self.signal = signum

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def rtt_limit_ms(baud: int, fw_cycles: float, f_cpu: int) -> float:
    """The physical floor of a round trip: SENSOR and ACTUATE on the wire plus the step."""
    bits = 10 * (wire_len(MsgType.SENSOR) + wire_len(MsgType.ACTUATE))
    return 1e3 * (bits / baud + fw_cycles / f_cpu)


def _pcts(v: np.ndarray, scale: float = 1.0) -> dict[str, float | None]:
    v = v[np.isfinite(v)]
    if not len(v):
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(v, 50)) * scale, "p99": float(np.percentile(v, 99)) * scale,
            "max": float(v.max()) * scale}


def run_hil(
    run: RunConfig,
    opts: HilOptions,
    out_dir: Path,
    *,
    open_port: Callable[[str, int], Any],
    firmware_info: dict[str, Any] | None = None,
    check_alive: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Run the scenario against the MCU on ``opts.port``; write the run directory as it goes.

    ``open_port(port, baud)`` gives the transport; ``check_alive`` raises when the MCU is
    known to be gone (the virtual MCU's process). Returns the summary (also written)."""
    check_rate(run, opts.rate_hz)
    period = 1.0 / opts.rate_hz
    transport = open_port(opts.port, opts.baud)
    if opts.faults is not None and opts.faults.active:
        transport = FaultyTransport(transport, opts.faults)
    link = Link(transport)
    params = params_for_run(run)
    try:
        # A board resets when its port opens (DTR) and runs its bootloader first: ~1-2 s.
        hello = link.hello(timeout=0.5, tries=8 if opts.target == "serial" else 4)
        check_hello(hello, param_hash=params_hash(params), mode=params.mode)
    except RunError as e:
        transport.close()
        raise RunError(f"{opts.port}: {e}") from None
    except UserError:
        transport.close()
        raise

    out_dir.mkdir(parents=True, exist_ok=True)
    write_resolved(run, out_dir / "scenario.toml")
    firmware = {"build_id": f"0x{hello.build_id:08x}", "param_hash": f"0x{hello.param_hash:08x}",
                "protocol_version": hello.version, "f_cpu": hello.f_cpu, "mode": hello.mode,
                **(firmware_info or {})}
    write_json(out_dir / "firmware.json", firmware)
    steps = run.steps
    rec = ArrayRecorder(out_dir / ARRAYS_FILE, steps)
    rr_rec = None
    if opts.rerun:
        from hil_bench.viz.rerun_log import RerunRecorder

        rr_rec = RerunRecorder(out_dir / "recording.rrd", f"{run.name}-{out_dir.name}",
                               opts.live_url)

    plant = Plant(run)
    realtime = opts.mode == "realtime"
    misses = 0
    events = _Events()
    last_cmd = (0, 0)
    stopped_by: str | None = None
    t_start = time.perf_counter()
    loop_done = False  # False in the summary means: ended by an exception
    error: RunError | None = None
    next_status = 0.0
    log_s = 0.0  # wall time the loop spent recording (arrays + rerun), to report its share
    cpu0 = time.process_time()
    gc.collect()
    gc.disable()  # no collector pauses inside the loop
    try:
        with _StopFlag() as flag:
            t0 = time.perf_counter() + 0.05
            t_start = t0
            for k in range(steps):
                if flag.stop:
                    stopped_by = signal.Signals(flag.signal or signal.SIGINT).name
                    break
                deadline = t0 + k * period
                if realtime:
                    _wait_until(deadline)
                now = time.perf_counter()
                lateness_us = (now - deadline) * 1e6 if realtime else math.nan
                f = plant.sense()
                y, extra = plant.y, (plant.motor_torque(), plant.lean_torque(), plant.push_force())
                msg = Sensor(t_us=int(round(plant.t * 1e6)) & 0xFFFFFFFF, gyro=f.gyro,
                             acc_x=f.acc_x, acc_z=f.acc_z, enc_l=f.enc_l, enc_r=f.enc_r)
                seq = link.send(msg)
                sent = time.perf_counter()
                plant.integrate()  # [t_k, t_(k+1)) while the MCU computes
                acting = plant.duty_acting
                # The MCU has one period from the SENSOR: normally until t_(k+1); after a
                # stall of the bench itself (lateness), a full period from when it was sent.
                if realtime:
                    reply_by = max(t0 + (k + 1) * period, sent + period)
                    act = _await_actuate(link, seq, sent, reply_by, events.on_status)
                else:  # lost frames are sent again; the firmware answers a repeat in kind
                    act = None
                    for _ in range(int(LOCKSTEP_TIMEOUT_S / LOCKSTEP_RESEND_S)):
                        act = _await_actuate(link, seq, sent, time.perf_counter()
                                             + LOCKSTEP_RESEND_S, events.on_status)
                        if act is not None:
                            break
                        link.transport.write(encode_frame(msg, seq))
                        events.resent += 1
                    if act is None:
                        if check_alive is not None:
                            check_alive()
                        raise RunError(f"{opts.port}: no ACTUATE for sample {k} within "
                                       f"{LOCKSTEP_TIMEOUT_S:g} s: the MCU stopped answering")
                if act is None:
                    misses += 1
                    events.missed_in_a_row += 1
                    if events.mcu_failsafe:
                        last_cmd = (0, 0)  # the MCU said it switched its outputs off
                    cmd, missed, rtt_ms = last_cmd, 1, math.nan
                    a = None
                    if events.missed_in_a_row * period >= DEAD_AFTER_S:
                        if check_alive is not None:
                            check_alive()
                        raise RunError(f"{opts.port}: no ACTUATE for {DEAD_AFTER_S:g} s: "
                                       "the link is dead or the MCU stopped")
                else:
                    a, rtt_ms = act
                    cmd, missed = (a.duty_l, a.duty_r), 0
                    events.missed_in_a_row = 0
                    events.mcu_failsafe = bool(a.flags & Flag.FAILSAFE)
                plant.queue(*cmd)
                last_cmd = cmd
                t_log = time.perf_counter()
                rec.write((
                    k, k * period, *y, *extra,
                    f.gyro, f.acc_x, f.acc_z, f.enc_l, f.enc_r,
                    cmd[0], cmd[1], acting[0], acting[1],
                    a.flags if a else 0,
                    a.pitch if a else math.nan, math.nan, math.nan, math.nan, math.nan,
                    a.h_hat if a else math.nan, a.torque if a else math.nan, math.nan, math.nan,
                    a.cycles if a else 0, rtt_ms, lateness_us, missed,
                ))  # fmt: skip
                if (k + 1) % FLUSH_EVERY == 0:
                    _flush(rec, rr_rec)
                log_s += time.perf_counter() - t_log
                if opts.status_line and time.perf_counter() >= next_status:
                    next_status = time.perf_counter() + STATUS_EVERY_S
                    _status(k * period, y[1], cmd, misses, rtt_ms)
            loop_done = True
    except RunError as e:
        error = e
    except (OSError, serial.SerialException) as e:  # the port went away under the loop
        error = RunError(f"{opts.port}: the link failed: {e}")
        if check_alive is not None:
            try:
                check_alive()
            except RunError as dead:  # the MCU's own exit says more
                error = dead
    finally:
        wall_s = time.perf_counter() - t_start
        cpu_s = time.process_time() - cpu0
        gc.enable()
        if opts.status_line:
            print(file=sys.stderr)
        _flush(rec, rr_rec, final=True)
        rec.flush()
        mcu_status = _stop_mcu(link) if error is None else None
        stats = link.stats()  # after STOP, so it covers the same frames as the fault counts
        arr = np.array(rec.arr[: rec.rows])
        rec.close()
        if rr_rec is not None:
            rr_rec.close()
        summary = summarize(arr, run, target=opts.target, fall_time=plant.fall_time)
        cycles = arr["fw_cycles"][arr["missed"] == 0].astype(float)
        med_cycles = float(np.median(cycles)) if len(cycles) else 0.0
        summary.update({
            "mode": opts.mode,
            "rate_hz": opts.rate_hz,
            "baud": opts.baud,
            "port": opts.port,
            "wall_s": wall_s,
            "cpu_s": cpu_s,  # the bench process, all threads (rerun encodes in its own)
            "logging_share": log_s / wall_s if wall_s > 0 else None,
            "deadline_misses": misses,
            "failsafe_events": events.failsafe_events,
            "resent_frames": events.resent,
            "crc_errors": stats.crc_errors,
            "framing_errors": stats.framing_errors,
            "dropped_frames": stats.seq_gaps,
            "duplicate_frames": stats.duplicates,
            "rtt_ms": _pcts(arr["rtt_ms"].astype(float)),
            "rtt_limit_ms": rtt_limit_ms(opts.baud, med_cycles, hello.f_cpu),
            "lateness_us": _pcts(arr["lateness_us"].astype(float)),
            "fw_cycles": {"p50": med_cycles, "max": float(cycles.max()) if len(cycles) else 0.0},
            "mcu_status": None if mcu_status is None else dataclasses.asdict(mcu_status),
            "faults": {k: v for k, v in link.report().items() if k != "link"} or None,
            "firmware": firmware,
            "completed": loop_done and error is None and stopped_by is None,
            "stopped_by": stopped_by,
            "error": None if error is None else str(error),
            "recording": str(out_dir),
        })  # fmt: skip
        write_json(out_dir / SUMMARY_FILE, summary)
        close = getattr(transport, "close", None)
        if close is not None:
            close()
    if error is not None:
        raise error
    return summary


def check_rate(run: RunConfig, rate_hz: float) -> None:
    """The bench's rate is the plant's and the firmware's sample rate: one number, config/."""
    if abs(1.0 / rate_hz - 1.0 / run.vehicle.sampling.rate_hz) > 1e-12:
        raise UserError(f"--rate {rate_hz:g} Hz differs from the firmware's and plant's "
                        f"sample rate {run.vehicle.sampling.rate_hz:g} Hz (config/vehicle.toml "
                        f"[sampling] rate_hz): change it there")


def run_on_vmcu(run: RunConfig, opts: HilOptions, out_dir: Path) -> dict[str, Any]:
    """run_hil against the firmware built for ``run``, in a virtual MCU started for it."""
    from hil_bench.fwbuild import build_firmware

    check_rate(run, opts.rate_hz)
    from hil_bench.link import open_transport
    from hil_bench.vmcu import VirtualMCU

    # The virtual MCU's UART is paced by the firmware's UBRR, not by the pty: the firmware
    # must be built for the baud the bench assumes (its wire-time floor, rtt_limit_ms).
    # Built from a scratch copy of the scenario: a failed build leaves no half run directory.
    with tempfile.TemporaryDirectory(prefix="hil-bench-build-") as tmp:
        write_resolved(run, Path(tmp) / "scenario.toml")
        elf = build_firmware(run, Path(tmp) / "scenario.toml", opts.baud)
    with VirtualMCU(elf, mode=opts.mode) as mcu:
        opts.port = mcu.port
        summary = run_hil(run, opts, out_dir, open_port=open_transport,
                          firmware_info={"elf": str(elf)}, check_alive=mcu.check)
    if mcu.report is not None:
        summary["vmcu"] = mcu.report.line
        write_json(out_dir / SUMMARY_FILE, summary)
    return summary


def _stop_mcu(link: Link) -> Status | None:
    """STOP: the MCU zeroes its duty now; its STATUS answer closes the run's report."""
    for _ in range(3):  # a lost frame or a stalled machine: ask again
        try:
            link.send(Stop())
            frame = link.recv_type(Status, 0.5)
        except OSError:
            return None
        if frame is not None:
            return frame.msg  # type: ignore[return-value]
    return None


def _flush(rec: ArrayRecorder, rr_rec: Any, final: bool = False) -> None:
    """Hand the newest rows to rerun. The arrays need no flush here: rows written into the
    shared memory map are in the page cache at once and survive a crash of this process;
    msync (at close) would only block the loop."""
    if rr_rec is not None:
        rr_rec.flush(rec.arr, rec.rows, final)


def _wait_until(deadline: float) -> None:
    """Sleep to SPIN_S before the deadline, then spin: sleep alone overshoots ~1 ms."""
    remaining = deadline - time.perf_counter()
    if remaining > SPIN_S:
        time.sleep(remaining - SPIN_S)
    while time.perf_counter() < deadline:
        pass


@dataclasses.dataclass
class _Events:
    """What the MCU said besides ACTUATE, and the loop's own bookkeeping of gaps."""

    failsafe_events: int = 0  # unsolicited STATUS: the MCU's failsafe engaged
    mcu_failsafe: bool = False
    missed_in_a_row: int = 0
    resent: int = 0  # lockstep: SENSOR frames sent again after a lost frame

    def on_status(self, s: Status) -> None:
        if s.flags & Flag.FAILSAFE and not self.mcu_failsafe:
            self.failsafe_events += 1
            self.mcu_failsafe = True


def _await_actuate(
    link: Link, seq: int, sent: float, reply_by: float, on_status: Callable[[Status], None]
) -> tuple[Actuate, float] | None:
    """The ACTUATE answering SENSOR ``seq`` and its round trip [ms] from ``sent``, or None
    after ``reply_by``. Stale answers (to earlier samples) are skipped; STATUS frames the
    MCU sends on its own (failsafe) go to ``on_status``."""
    while True:
        left = reply_by - time.perf_counter()
        if left <= 0:
            return None
        frame = link.recv(left)
        if frame is None:
            return None
        m = frame.msg
        if isinstance(m, Status):
            on_status(m)
        elif isinstance(m, Actuate) and m.echo_seq == seq:
            return m, (time.perf_counter() - sent) * 1e3


def _status(t: float, pitch: float, cmd: tuple[int, int], misses: int, rtt_ms: float) -> None:
    rtt = f"{rtt_ms:5.2f} ms" if math.isfinite(rtt_ms) else "   -  "
    print(f"\rt {t:6.2f} s  pitch {math.degrees(pitch):+6.2f} deg  duty {cmd[0] / 32767:+.3f}"
          f"  misses {misses}  rtt {rtt}", end="", file=sys.stderr, flush=True)
