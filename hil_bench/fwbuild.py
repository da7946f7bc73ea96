"""Building the AVR firmware for a run's parameters (make -C firmware avr).

Each parameter set and baud rate gets its own build directory,
firmware/build/avr-<param hash>-<baud>/, so runs of different scenarios or link speeds do not
rebuild each other's firmware.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

from hil_bench.config import RunConfig
from hil_bench.core import FIRMWARE_DIR, make_failure, params_for_run, params_hash
from hil_bench.errors import UserError
from hil_bench.link.protocol import DEFAULT_BAUD  # also firmware/Makefile's BAUD


def build_firmware(run: RunConfig, scenario_file: Path, baud: int = DEFAULT_BAUD) -> Path:
    """Build (if needed) the firmware for ``run``, whose resolved scenario is in
    ``scenario_file``, with its USART at ``baud``; return the ELF's path."""
    h = params_hash(params_for_run(run))
    build = f"build/avr-{h:08x}-{baud}"
    try:
        res = subprocess.run(
            ["make", "-s", "-C", str(FIRMWARE_DIR), "avr", f"SCENARIO={scenario_file.resolve()}",
             f"AVR_BUILD={build}", f"BAUD={baud}"],
            capture_output=True, text=True,
        )
    except FileNotFoundError:
        raise UserError("cannot build the firmware: 'make' not found (run make setup)") from None
    if res.returncode != 0:
        raise UserError(f"building the firmware failed: {make_failure(res)}")
    return FIRMWARE_DIR / build / "hil_fw.elf"
