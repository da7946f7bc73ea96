"""A foreign firmware for the tests: a PD balancer of our own (pd_fw.c), written from
docs/protocol.md and docs/own-firmware.md and sharing no code with firmware/, as a team
bringing its own firmware would. ``build(out_dir)`` compiles it with avr-gcc and returns
the ELF; the ``foreign_elf`` fixture (tests/conftest.py) builds it once a session."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from hil_bench.boards import F_CPU, MCU
from hil_bench.link.protocol import DEFAULT_BAUD

SOURCE = Path(__file__).resolve().parent / "pd_fw.c"


def build(out_dir: Path, baud: int = DEFAULT_BAUD) -> Path:
    """``out_dir``/pd_fw-BAUD.elf, for the boards' MCU and clock (hil_bench.boards), at ``baud``.
    Raises RuntimeError naming what failed (no avr-gcc, a compiler error)."""
    if shutil.which("avr-gcc") is None:
        raise RuntimeError("avr-gcc not installed")
    out_dir.mkdir(parents=True, exist_ok=True)
    elf = out_dir / f"pd_fw-{baud}.elf"
    cmd = ["avr-gcc", f"-mmcu={MCU}", f"-DF_CPU={F_CPU}UL", f"-DBAUD={baud}UL",
           "-Os", "-std=gnu99", "-Wall", "-Wextra", "-Werror", "-o", str(elf), str(SOURCE),
           "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        raise RuntimeError(f"building {SOURCE.name} failed:\n{r.stderr}")
    return elf
