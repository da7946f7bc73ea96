"""The boards the firmware runs on: one table for flashing them (avrdude) and for the
virtual MCU's copy of their bootloaders.

Every supported board is an ATmega328P at 16 MHz; the firmware is built for ``MCU`` and
``F_CPU`` (hil_bench.codegen writes them into the build), and the virtual MCU runs at it.
This is the home of the board's constants: the Makefiles get them from here
(``make_vars``; firmware/board.mk), as do the tests and the benchmarks.

    python -m hil_bench.boards      # MCU:=atmega328p F_CPU:=16000000 ... (for make)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hil_bench.errors import UserError
from hil_bench.paths import SIM_DIR

MCU = "atmega328p"
AVRDUDE_PART = "m328p"
F_CPU = 16_000_000  # [Hz]
# The firmware image's budgets on the 328P's 32 KiB flash and 2 KiB RAM: room is left for
# the 512-byte bootloader and for the stack. The firmware build fails above them.
FLASH_MAX = 24 * 1024  # [bytes] .text + .data
RAM_MAX = 1536  # [bytes] static RAM: .data + .bss + .noinit
ARDUINO_BOOTLOADERS = Path("/usr/share/arduino/hardware/arduino/avr/bootloaders")
# The Uno's (and the new Nano's) optiboot is built by sim/Makefile from the source in
# Debian's arduino-core-avr: the package's prebuilt optiboot_atmega328.hex is 532 bytes and
# runs past the end of the flash (see sim/Makefile). ATmegaBOOT is used as shipped.
OPTIBOOT_HEX = SIM_DIR / "build" / "boot" / "optiboot_atmega328.hex"
ATMEGABOOT_HEX = ARDUINO_BOOTLOADERS / "atmega" / "ATmegaBOOT_168_atmega328.hex"


@dataclass(frozen=True)
class Board:
    programmer: str  # avrdude -c
    baud: int  # the bootloader's serial speed (avrdude -b)
    bootloader: str  # what it runs, for messages
    bootloader_hex: Path  # the same bootloader, for the virtual MCU


BOARDS: dict[str, Board] = {
    "uno": Board("arduino", 115200, "optiboot 4.4", OPTIBOOT_HEX),
    "nano": Board("arduino", 115200, "optiboot 4.4 (new bootloader)", OPTIBOOT_HEX),
    "nano-old": Board("arduino", 57600, "ATmegaBOOT (old bootloader)", ATMEGABOOT_HEX),
}


USART_TOLERANCE = 0.03  # avr-libc's util/setbaud.h BAUD_TOL (percent) as the firmware builds it
STANDARD_BAUDS = (9600, 19200, 38400, 57600, 76800, 115200, 230400, 250000, 500000, 1000000,
                  2000000)


def usart_error(baud: int, f_cpu: int = F_CPU) -> float:
    """The smallest relative rate error the AVR's USART gets for ``baud`` (UBRR 0..4095,
    normal or double speed), as util/setbaud.h computes UBRR."""
    best = float("inf")
    for div in (16, 8):
        ubrr = round(f_cpu / (div * baud)) - 1
        if 0 <= ubrr <= 4095:
            best = min(best, abs(f_cpu / (div * (ubrr + 1)) - baud) / baud)
    return best


def usart_rates(f_cpu: int = F_CPU) -> tuple[list[int], list[int]]:
    """The standard rates the USART makes exactly, and those it makes within tolerance."""
    ok = [b for b in STANDARD_BAUDS if usart_error(b, f_cpu) <= USART_TOLERANCE]
    exact = [b for b in ok if usart_error(b, f_cpu) == 0.0]
    return exact, [b for b in ok if b not in exact]


def check_usart_baud(baud: int, f_cpu: int = F_CPU) -> None:
    """The firmware's USART must make ``baud`` within tolerance (UserError naming --baud)."""
    err = usart_error(baud, f_cpu)
    if err > USART_TOLERANCE:
        exact, near = usart_rates(f_cpu)
        got = "no UBRR setting" if err == float("inf") else f"{100 * err:.1f} % off at best"
        raise UserError(
            f"--baud {baud}: the {MCU}'s USART at {f_cpu / 1e6:g} MHz cannot make it ({got}); "
            f"exact rates: {', '.join(map(str, exact))}; within {100 * USART_TOLERANCE:g} %: "
            f"{', '.join(map(str, near))}")


def make_vars() -> dict[str, str]:
    """The board's constants as the Makefiles name them (firmware/board.mk)."""
    return {"MCU": MCU, "F_CPU": str(F_CPU), "FLASH_MAX": str(FLASH_MAX),
            "RAM_MAX": str(RAM_MAX)}


if __name__ == "__main__":  # for a make by hand (firmware/board.mk)
    print(" ".join(f"{k}:={v}" for k, v in make_vars().items()))
