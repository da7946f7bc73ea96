"""An example of a foreign firmware: a PD balancer (firmware/examples/pd_fw.c) written from
docs/protocol.md and docs/own-firmware.md alone, sharing no code with firmware/core, as a
team bringing its own firmware would. The tests run it as such (the ``foreign_elf``
fixture); the rate benchmark uses it as a light firmware (a ~0.7 ms float step).
``build`` compiles it with avr-gcc for the boards' MCU and clock."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from hil_bench.boards import F_CPU, MCU
from hil_bench.link.protocol import DEFAULT_BAUD
from hil_bench.paths import FIRMWARE_DIR

SOURCE = FIRMWARE_DIR / "examples" / "pd_fw.c"
RATE_HZ = 100.0  # the rate its constants are written for
TAU_S = 0.49  # its complementary filter's time constant: ALPHA 0.98 at 100 Hz


def build(out_dir: Path, baud: int = DEFAULT_BAUD, rate_hz: float = RATE_HZ) -> Path:
    """``out_dir``/pd_fw-BAUD[-RATE].elf at ``baud``, its period and filter for
    ``rate_hz``. RuntimeError naming what failed (no avr-gcc, a compiler error)."""
    if shutil.which("avr-gcc") is None:
        raise RuntimeError("avr-gcc not installed")
    out_dir.mkdir(parents=True, exist_ok=True)
    rate = []
    if rate_hz != RATE_HZ:
        period = 1.0 / rate_hz
        rate = [f"-DPERIOD_S={period!r}f", f"-DALPHA={TAU_S / (TAU_S + period)!r}f"]
    elf = out_dir / (f"pd_fw-{baud}.elf" if not rate else f"pd_fw-{baud}-{rate_hz:g}.elf")
    cmd = ["avr-gcc", f"-mmcu={MCU}", f"-DF_CPU={F_CPU}UL", f"-DBAUD={baud}UL", *rate,
           "-Os", "-std=gnu99", "-Wall", "-Wextra", "-Werror", "-o", str(elf), str(SOURCE),
           "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        raise RuntimeError(f"building {SOURCE.name} failed:\n{r.stderr}")
    return elf
