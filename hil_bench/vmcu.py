"""The virtual MCU: the firmware ELF in simavr, its UART0 on a pseudo-terminal.

``VirtualMCU`` runs ``sim/build/hil-vmcu`` (built with ``make -C sim`` when needed) and
gives the port its UART0 is on; the bench, avrdude or any serial tool opens that port as
if it were a board. ``hil-bench vmcu`` (hil_bench.commands.vmcu) runs it standalone. See
docs/vmcu.md.
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from hil_bench.boards import BOARDS, F_CPU, MCU, USART_TOLERANCE
from hil_bench.build import VMCU_BIN, build_sim
from hil_bench.errors import RunError, UserError
from hil_bench.paths import FIRMWARE_DIR, SIM_DIR, rel
from hil_bench.runner.pacing import PACINGS
from hil_bench.runner.stop import SIGNALS as STOP_SIGNALS

DEFAULT_ELF = FIRMWARE_DIR / "build" / "avr" / "hil_fw.elf"

# Exit status of hil-vmcu: sim/vmcu.h's VMCU_EXITS, name -> status (tests/test_vmcu_contract.py
# holds the two tables together); SIGNAL + n: stopped by signal n.
EXIT_CODES = {"STOPPED": 0, "RUNTIME": 1, "USAGE": 2, "CRASHED": 3, "HALTED": 4, "SIGNAL": 128}
EXIT_STOPPED = EXIT_CODES["STOPPED"]
EXIT_USAGE = EXIT_CODES["USAGE"]
EXIT_SIGNAL = EXIT_CODES["SIGNAL"]

BEHIND_KEEP = 10_000  # lag episodes kept (the oldest dropped)


@dataclass(frozen=True)
class StepProfile:
    """One control step of a --profile file (sim/vmcu_prof.c): the cycle of its first
    mark, its cycles from there to its end mark, and the cycles of each stage by number
    (hil_bench.core.STAGES names them)."""

    start_cycle: int
    total: int
    stages: dict[int, int]


def read_profile(path: str | os.PathLike[str]) -> list[StepProfile]:
    """The steps of a profile hil-vmcu wrote (``VirtualMCU(profile=path)``), in order."""
    steps = []
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        start, total, *stages = line.split()
        pairs = (s.split(":") for s in stages)
        steps.append(StepProfile(int(start), int(total), {int(k): int(v) for k, v in pairs}))
    return steps


@dataclass(frozen=True)
class VmcuReport:
    """The exit report of hil-vmcu (its "report" status line): emulated cycles and speed
    relative to real time, and the same as one line for people."""

    cycles: int
    emulated_s: float
    wall_s: float
    speed: float  # emulated seconds per wall second
    line: str

    @classmethod
    def from_event(cls, event: dict[str, Any]) -> VmcuReport:
        return cls(
            cycles=int(event["cycles"]),
            emulated_s=float(event["emulated_s"]),
            wall_s=float(event["wall_s"]),
            speed=float(event["speed"]),
            line=str(event["line"]),
        )


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def resolve_bootloader(name: str | os.PathLike[str]) -> Path:
    """A board name (uno, nano, nano-old) or a path to an Intel HEX bootloader."""
    key = str(name)
    if key in BOARDS:
        path = BOARDS[key].bootloader_hex
        if not path.exists():
            raise UserError(
                f"bootloader for {key} not found: {path} (needs Debian's arduino-core-avr"
                + (", then make -C sim" if path.is_relative_to(SIM_DIR) else "")
                + ")"
            )
        return path
    path = Path(name)
    if not path.exists():
        raise UserError(
            f"bootloader not found: {name} (give a HEX file or one of {', '.join(BOARDS)})"
        )
    return path


def _check_elf(elf: Path) -> None:
    if elf.exists():
        return
    if elf.resolve() == DEFAULT_ELF.resolve():
        raise UserError(
            f"the firmware is not built: {rel(DEFAULT_ELF)} is missing "
            "(build it: make -C firmware avr)"
        )
    raise UserError(f"ELF not found: {elf}")


class VirtualMCU:
    """hil-vmcu as a context manager: ``with VirtualMCU(elf) as mcu: open(mcu.port) ...``.

    ``pacing`` (hil-vmcu's ``--mode``) is "lockstep" or "realtime"; None means lockstep for
    an ELF and realtime for a bootloader (bootloaders time out on the MCU's clock).
    ``bootloader`` is a board name (uno, nano, nano-old) or a HEX path; without ``elf`` the
    application flash is empty.
    ``link`` is the symlink to the pty (a temporary path if None); ``port`` gives it.
    ``gdb_port`` starts simavr's GDB server, on 127.0.0.1 unless ``gdb_host`` names another
    address (it has no authentication).
    ``baud`` is the rate the host's end of the link runs at: a firmware whose UART0 runs
    at another rate (beyond boards.USART_TOLERANCE) is refused as soon as a byte moves,
    a UserError naming both rates (None: not checked, as with a bootloader and then an
    application, each at its own rate).
    ``profile`` is a file for the cycle profile of the firmware's marked stages, written as
    it runs and complete once it has stopped (``read_profile``; docs/vmcu.md).

    Failures become errors: UserError (exit code 2) for what the user can fix (no ELF, an
    ELF for another MCU), RunError (exit code 1) when the virtual MCU dies or the firmware
    crashes, with hil-vmcu's one-line message. On leaving the ``with`` block it is stopped
    (SIGTERM, then kill); ``report`` then holds its exit report and ``stopped_by`` the
    signal that stopped it (SIGTERM then; None if it ended by itself).
    """

    def __init__(
        self,
        elf: str | os.PathLike[str] | None = None,
        bootloader: str | os.PathLike[str] | None = None,
        link: str | os.PathLike[str] | None = None,
        pacing: str | None = None,
        vcd: str | os.PathLike[str] | None = None,
        gdb_port: int | None = None,
        *,
        gdb_host: str | None = None,
        mcu: str = MCU,
        freq: int = F_CPU,
        step_ms: float | None = None,
        baud: int | None = None,
        reset_on_open: bool | None = None,
        flash_out: str | os.PathLike[str] | None = None,
        cycles: int | None = None,
        profile: str | os.PathLike[str] | None = None,
        verbose: bool = False,
        echo_stderr: bool = False,
        start_timeout: float = 10.0,
    ) -> None:
        if pacing is not None and pacing not in PACINGS:
            raise UserError(f"unknown pacing {pacing!r} ({' or '.join(PACINGS)})")
        if step_ms is not None and not (math.isfinite(step_ms) and step_ms >= 0):
            # 0 is meaningful: every burst of input at once (docs/vmcu.md)
            raise UserError(f"--step-ms {step_ms:g}: must be a number of milliseconds >= 0")
        self.elf = Path(elf) if elf is not None else None
        if self.elf is None and bootloader is None:
            self.elf = DEFAULT_ELF
        self.bootloader = bootloader
        self.pacing = pacing
        self.vcd = Path(vcd) if vcd is not None else None
        self.gdb_port = gdb_port
        self.gdb_host = gdb_host
        self.mcu = mcu
        self.freq = freq
        self.step_ms = step_ms
        self.baud = baud
        self.reset_on_open = reset_on_open
        self.flash_out = Path(flash_out) if flash_out is not None else None
        self.cycles = cycles
        self.profile = Path(profile) if profile is not None else None
        self.verbose = verbose
        self.echo_stderr = echo_stderr
        self.start_timeout = start_timeout
        self._link_arg = Path(link) if link is not None else None
        self._tmpdir: str | None = None
        self.link: Path | None = None
        self.pty: str | None = None
        self.gdb_address: str | None = None  # "host:port" the GDB server listens on
        self.report: VmcuReport | None = None
        self.returncode: int | None = None
        self._proc: subprocess.Popen[str] | None = None
        self._lines: collections.deque[str] = collections.deque(maxlen=400)
        self._readers: list[threading.Thread] = []
        self._ready = threading.Event()
        self._error: str | None = None  # the message of hil-vmcu's "error" status line
        # realtime: (from, to [perf_counter s], by up to [ms]) when the emulator fell behind
        self.behind: collections.deque[tuple[float, float, float]] = collections.deque(
            maxlen=BEHIND_KEEP
        )

    # -- public -------------------------------------------------------------------------

    @property
    def port(self) -> str:
        """The path to open (the symlink to the pty)."""
        if self.link is None:
            raise RunError("the virtual MCU is not running")
        return str(self.link)

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc else None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def output(self) -> str:
        """What hil-vmcu wrote on stderr (the last few hundred lines)."""
        return "\n".join(self._lines)

    def command(self, status_fd: int | None = None) -> list[str]:
        """The argument list hil-vmcu is started with (paths checked, no shell); its status
        lines on ``status_fd`` (first, so that what is wrong with the rest goes there)."""
        args = [str(VMCU_BIN)]
        if status_fd is not None:
            args += ["--status-fd", str(status_fd)]
        if self.elf is not None:
            _check_elf(self.elf)
            args += ["--elf", str(self.elf), "--mcu", self.mcu, "--freq", str(self.freq)]
        if self.bootloader is not None:
            args += ["--bootloader", str(resolve_bootloader(self.bootloader))]
            if self.elf is None:
                args += ["--mcu", self.mcu, "--freq", str(self.freq)]
        if self.pacing is not None:
            args += ["--mode", self.pacing]
        if self.step_ms is not None:
            args += ["--step-ms", f"{self.step_ms:g}"]
        if self.baud is not None:
            tolerance = f"{100 * USART_TOLERANCE:g}"  # percent; its home is boards.py
            args += ["--baud", str(int(self.baud)), "--baud-tolerance", tolerance]
        if self.reset_on_open is not None:
            args.append("--reset-on-open" if self.reset_on_open else "--no-reset-on-open")
        if self.vcd is not None:
            args += ["--vcd", str(self.vcd)]
        if self.gdb_port is not None:
            args += ["--gdb", str(int(self.gdb_port))]
        if self.gdb_host is not None:
            args += ["--gdb-host", self.gdb_host]
        if self.flash_out is not None:
            args += ["--flash-out", str(self.flash_out)]
        if self.cycles is not None:
            args += ["--cycles", str(int(self.cycles))]
        if self.profile is not None:
            args += ["--profile", str(self.profile)]
        if self.verbose:
            args.append("--verbose")
        if self.link is not None:
            args += ["--link", str(self.link)]
        return args

    def start(self) -> VirtualMCU:
        if self._proc is not None:
            raise RunError("the virtual MCU is already started")
        if self._link_arg is not None:
            self.link = self._link_arg
        else:
            self._tmpdir = tempfile.mkdtemp(prefix="hil-vmcu-")
            self.link = Path(self._tmpdir) / "tty"
        try:
            if self.elf is not None:
                _check_elf(self.elf)  # before building anything
            build_sim()
            if self.link.is_symlink():
                self.link.unlink()  # stale, from a run that was killed
            self._spawn()
            self._wait_ready()
        except BaseException:
            self._kill()
            self._cleanup()
            raise
        return self

    def behind_ms(self, t0: float, t1: float) -> float:
        """How far (at most) the emulated clock was behind wall time during [t0, t1]
        (perf_counter s; realtime mode), from the episodes hil-vmcu has reported: 0 if it
        kept within 1 ms of it."""
        return max((ms for a, b, ms in list(self.behind) if a <= t1 and b >= t0), default=0.0)

    def stop(self, timeout: float = 5.0) -> VmcuReport | None:
        """Stop it (SIGTERM, then kill after ``timeout``); returns the exit report."""
        if self._proc is None:
            return self.report
        if self._proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self._proc.send_signal(signal.SIGTERM)
            try:
                self._proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self._kill()
        self._finish()
        self._cleanup()
        return self.report

    def exited(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for it to exit by itself; whether it has."""
        if self._proc is None:
            raise RunError("the virtual MCU is not started")
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return False
        return True

    def wait(self, timeout: float | None = None) -> VmcuReport | None:
        """Wait until it exits by itself (--cycles, a signal, a crash); raises on failure."""
        if self._proc is None:
            raise RunError("the virtual MCU is not started")
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired as e:
            raise RunError(f"the virtual MCU still runs after {timeout:g} s") from e
        self._finish()
        self._cleanup()
        err = self.failure()
        if err is not None:
            raise err
        return self.report

    def check(self) -> None:
        """Raise the error if it has died (crashed firmware, ...); no-op while it runs."""
        if self._proc is not None and self._proc.poll() is not None:
            self._finish()
            err = self.failure()
            if err is not None:
                raise err

    def reset(self) -> None:
        """External reset (MCUSR.EXTRF), as a DTR pulse or the reset button gives."""
        if not self.running or self._proc is None:
            raise RunError("the virtual MCU is not running")
        self._proc.send_signal(signal.SIGUSR1)

    @property
    def stopped_by(self) -> signal.Signals | None:
        """The signal hil-vmcu was stopped by (it exits 128 + n), None otherwise."""
        code = self.returncode
        if code is None or code - EXIT_SIGNAL not in STOP_SIGNALS:
            return None
        return signal.Signals(code - EXIT_SIGNAL)

    def failure(self) -> UserError | None:
        """The error for how it ended (None if it was stopped, by --cycles or a signal, or
        still runs)."""
        code = self.returncode
        if code is None or code == EXIT_STOPPED or self.stopped_by is not None:
            return None
        msg = self._error_line()
        if code == EXIT_USAGE:
            return UserError(f"virtual MCU: {msg or 'bad arguments'}")
        if code < 0:
            sig = signal.Signals(-code).name if -code in signal.valid_signals() else -code
            return RunError(f"virtual MCU died ({sig}){': ' + msg if msg else ''}")
        return RunError(f"virtual MCU: {msg or f'exited with status {code}'}")

    def __enter__(self) -> VirtualMCU:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        died = self._proc is not None and self._proc.poll() is not None
        self.stop()
        err = self.failure() if died else None
        if err is not None:
            # The MCU dying is the cause of whatever the block ran into: say so.
            raise err from exc

    # -- internals ------------------------------------------------------------------------

    def _spawn(self) -> None:
        """hil-vmcu, its stderr (for people) and its status lines (for us) each read by a
        thread of its own."""
        status_r, status_w = os.pipe()
        try:
            self._proc = subprocess.Popen(
                [*self.command(status_fd=status_w), "--exit-with-parent"],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                pass_fds=(status_w,),
                text=True,
                errors="replace",
                start_new_session=True,  # Ctrl-C in a terminal is ours to pass on
            )
        except BaseException:
            os.close(status_r)
            raise
        finally:
            os.close(status_w)  # hil-vmcu's copy is the only writer: EOF when it exits
        status = os.fdopen(status_r, encoding="utf-8", errors="replace")
        self._readers = [
            threading.Thread(target=self._read_stderr, args=(self._proc.stderr,), daemon=True),
            threading.Thread(target=self._read_status, args=(status,), daemon=True),
        ]
        for t in self._readers:
            t.start()

    def _read_stderr(self, stream: IO[str] | None) -> None:
        if stream is None:
            return
        with stream:
            for raw in stream:
                line = raw.rstrip("\n")
                if self.echo_stderr:
                    print(line, file=sys.stderr, flush=True)
                self._lines.append(line)

    def _read_status(self, stream: IO[str]) -> None:
        with stream:
            for raw in stream:
                with contextlib.suppress(ValueError):
                    self._on_event(json.loads(raw))

    def _on_event(self, event: dict[str, Any]) -> None:
        """One status line of hil-vmcu (docs/vmcu.md)."""
        kind = event.get("event")
        if kind == "lag":  # realtime: wall times on CLOCK_MONOTONIC, perf_counter's clock
            span = (float(event["from_s"]), float(event["to_s"]), float(event["max_ms"]))
            self.behind.append(span)
        elif kind == "ready":
            gdb = event.get("gdb")
            self.gdb_address = str(gdb) if gdb else None
            self.pty = str(event["port"])
            self._ready.set()
        elif kind == "report":
            self.report = VmcuReport.from_event(event)
        elif kind == "error":
            self._error = str(event["message"])

    def _wait_ready(self) -> None:
        assert self._proc is not None and self.link is not None
        deadline = time.monotonic() + self.start_timeout
        while True:
            if self._ready.is_set() and self.link.is_symlink():
                with contextlib.suppress(OSError):
                    if os.readlink(self.link) == self.pty and os.path.exists(self.link):
                        return
            if self._proc.poll() is not None:
                self._finish()
                err = self.failure() or RunError(
                    f"virtual MCU exited before its port was ready: {self._error_line()}"
                )
                raise err
            if time.monotonic() > deadline:
                raise RunError(
                    f"virtual MCU did not create its port {self.link} within "
                    f"{self.start_timeout:g} s"
                )
            time.sleep(0.005)

    def _finish(self) -> None:
        if self._proc is None:
            return
        self.returncode = self._proc.wait()
        for t in self._readers:
            t.join(timeout=2.0)
        if self._proc.stderr is not None and not self._readers[0].is_alive():
            self._proc.stderr.close()

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self._proc.kill()
            self._proc.wait()

    def _cleanup(self) -> None:
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    def _error_line(self) -> str:
        """hil-vmcu's error message; the last line it wrote if it died before it could say
        (its usage, a crash of hil-vmcu itself)."""
        if self._error is not None:
            return self._error
        return _last_line(self.output).removeprefix("hil-vmcu: ")
