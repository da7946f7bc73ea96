"""Building the project's C parts with make: the core's host library, the AVR firmware for
a run's parameters and the virtual MCU. One wrapper, one way of saying why a build failed.

Each parameter set and baud rate gets its own firmware build directory,
firmware/build/avr-<param hash>-<baud>/, so runs of different scenarios or link speeds do
not rebuild each other's firmware. Builds of one thing by several processes at once take
turns (a file lock); the Makefiles write each product under a temporary name and rename it
into place, so no process ever loads a half-written library or ELF.

make gets the board's constants from hil_bench.boards (MCU, F_CPU and the image's budgets,
``board_args``) and the firmware's code generator runs in this interpreter (``PY``): the
builds work wherever hil_bench is installed, whatever the project's .venv holds.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from hil_bench.boards import make_vars
from hil_bench.errors import UserError
from hil_bench.paths import FIRMWARE_DIR, SIM_DIR

HOST_LIB = FIRMWARE_DIR / "build" / "host" / "libhilcore.so"
VMCU_BIN = SIM_DIR / "build" / "hil-vmcu"
MAKE_TIMEOUT_S = 300.0


def make_failure(res: subprocess.CompletedProcess[str]) -> str:
    """The line of a failed make that says why: the compiler's first error, which says more
    than make's closing "Error 1"; else the last line of output."""
    lines = [ln.strip() for ln in (res.stderr + "\n" + res.stdout).splitlines() if ln.strip()]
    if not lines:
        return "(no output)"
    errors = [ln for ln in lines if "error" in ln and not ln.startswith("make")]
    return errors[0] if errors else lines[-1]


@contextlib.contextmanager
def build_lock(name: str) -> Iterator[None]:
    """One build of ``name`` at a time across processes (concurrent runs, test workers):
    an exclusive flock on a file of the build cache, held while make runs."""
    locks = FIRMWARE_DIR / "build" / "locks"
    locks.mkdir(parents=True, exist_ok=True)
    with open(locks / f"{name}.lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def board_args() -> list[str]:
    """make's variables for the board (firmware/board.mk): its home is hil_bench.boards."""
    return [f"{k}={v}" for k, v in make_vars().items()]


def make(directory: Path, *targets: str, what: str, lock: str) -> None:
    """``make -s -C directory targets`` under ``build_lock(lock)``; UserError naming
    ``what`` and the cause on failure."""
    cmd = ["make", "-s", "--no-print-directory", "-C", str(directory), *targets]
    try:
        with build_lock(lock):
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=MAKE_TIMEOUT_S)
    except FileNotFoundError:
        raise UserError(f"cannot build {what}: 'make' not found (run make setup)") from None
    except subprocess.TimeoutExpired:
        raise UserError(f"building {what} timed out after {MAKE_TIMEOUT_S:g} s") from None
    if res.returncode != 0:
        raise UserError(f"building {what} failed: {make_failure(res)}")


def build_host_lib() -> Path:
    """The core's host library (make decides whether to rebuild); HIL_BENCH_CORE_LIB
    names another build of it (the tests' sanitizer build)."""
    override = os.environ.get("HIL_BENCH_CORE_LIB")
    if override:
        return Path(override)
    make(FIRMWARE_DIR, "host", what="the controller core", lock="host")
    return HOST_LIB


# What goes into a firmware image besides its parameters and baud (its build directory's
# name holds those): the firmware's sources and Makefiles, and the Python that writes its
# generated headers (the parameters, the fixed-point constants, the board's clock).
_FIRMWARE_INPUTS = ("firmware/core", "firmware/avr", "firmware/mk", "firmware/Makefile",
                    "firmware/board.mk", "hil_bench/codegen.py", "hil_bench/boards.py",
                    "hil_bench/core.py", "hil_bench/params.py")


def _newest_mtime(paths: list[Path]) -> float:
    newest = 0.0
    for p in paths:
        files = [f for f in p.iterdir() if f.is_file()] if p.is_dir() else [p]
        newest = max([newest, *(f.stat().st_mtime for f in files)])
    return newest


def firmware_is_current(build_dir: Path) -> bool:
    """make last found the image in ``build_dir`` up to date (its stamp, ``made``) after
    everything it is made of last changed: no make needed (make would run the code
    generator, half a second, to find nothing to do). The HEX must exist: it does only for
    an image within the budgets."""
    try:
        if not (build_dir / "hil_fw.hex").is_file():
            return False
        made = (build_dir / "made").stat().st_mtime
        return made >= _newest_mtime([FIRMWARE_DIR.parent / p for p in _FIRMWARE_INPUTS])
    except FileNotFoundError:
        return False


def build_firmware(param_hash: int, scenario_file: Path, baud: int) -> Path:
    """The firmware for the resolved scenario in ``scenario_file`` (whose parameters hash to
    ``param_hash``), its USART at ``baud``; returns the ELF's path."""
    build = f"build/avr-{param_hash:08x}-{baud}"
    if firmware_is_current(FIRMWARE_DIR / build):
        return FIRMWARE_DIR / build / "hil_fw.elf"
    started = time.time()  # inputs changed after this are not covered by this make
    make(FIRMWARE_DIR, "avr", f"SCENARIO={scenario_file.resolve()}", f"AVR_BUILD={build}",
         f"BAUD={baud}", f"PY={sys.executable}", *board_args(), what="the firmware",
         lock=build.removeprefix("build/"))
    stamp = FIRMWARE_DIR / build / "made"
    stamp.touch()
    os.utime(stamp, (started, started))
    return FIRMWARE_DIR / build / "hil_fw.elf"


_sim_lock = threading.Lock()
_sim_built = False


def build_sim(*targets: str) -> Path:
    """The virtual MCU (``make -C sim [targets]``), once per process; returns hil-vmcu."""
    global _sim_built
    with _sim_lock:
        if not _sim_built or targets:
            make(SIM_DIR, *targets, *board_args(), what="the virtual MCU (make -C sim)",
                 lock="sim")
            _sim_built = _sim_built or not targets
    return VMCU_BIN
