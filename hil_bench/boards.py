"""The boards the firmware runs on: one table for flashing them (avrdude) and for the
virtual MCU's copy of their bootloaders.

Every supported board is an ATmega328P at 16 MHz; the firmware is built for ``MCU`` and
``F_CPU`` (hil_bench.codegen writes them into the build), and the virtual MCU runs at it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hil_bench.paths import SIM_DIR

MCU = "atmega328p"
AVRDUDE_PART = "m328p"
F_CPU = 16_000_000  # [Hz]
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
