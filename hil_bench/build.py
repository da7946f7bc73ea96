"""Building the project's C parts with make: the core's host library, the AVR firmware for
a run's parameters and the virtual MCU. One wrapper, one way of saying why a build failed.

Each parameter set and baud rate gets its own firmware build directory,
firmware/build/avr-<param hash>-<baud>/, so runs of different scenarios or link speeds do
not rebuild each other's firmware.
"""

from __future__ import annotations

import os
import subprocess
import threading
from pathlib import Path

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


def make(directory: Path, *targets: str, what: str) -> None:
    """``make -s -C directory targets``; UserError naming ``what`` and the cause on failure."""
    cmd = ["make", "-s", "--no-print-directory", "-C", str(directory), *targets]
    try:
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
    make(FIRMWARE_DIR, "host", what="the controller core")
    return HOST_LIB


def build_firmware(param_hash: int, scenario_file: Path, baud: int) -> Path:
    """The firmware for the resolved scenario in ``scenario_file`` (whose parameters hash to
    ``param_hash``), its USART at ``baud``; returns the ELF's path."""
    build = f"build/avr-{param_hash:08x}-{baud}"
    make(FIRMWARE_DIR, "avr", f"SCENARIO={scenario_file.resolve()}", f"AVR_BUILD={build}",
         f"BAUD={baud}", what="the firmware")
    return FIRMWARE_DIR / build / "hil_fw.elf"


_sim_lock = threading.Lock()
_sim_built = False


def build_sim(*targets: str) -> Path:
    """The virtual MCU (``make -C sim [targets]``), once per process; returns hil-vmcu."""
    global _sim_built
    with _sim_lock:
        if not _sim_built or targets:
            make(SIM_DIR, *targets, what="the virtual MCU (make -C sim)")
            _sim_built = _sim_built or not targets
    return VMCU_BIN
