"""Helpers for the virtual-MCU tests (test_vmcu.py, test_flash.py): plain functions on a
serial port, an Intel HEX file or a subcommand; the test firmware itself comes from the
``testfw`` fixture (tests/conftest.py).

Those tests run the real hil-vmcu (simavr) over a real pty, against the tiny test firmware
in sim/testfw/ (echo, 1 kHz ticks, crash, halt, other MCUs); the bench firmware's own tests
are in test_firmware.py.
"""

from __future__ import annotations

import argparse
import struct
import sys
import time
from collections.abc import Callable
from pathlib import Path

import serial

from hil_bench.errors import UserError


def open_port(path: str, timeout: float = 3.0) -> serial.Serial:
    """pyserial on the virtual MCU's pty, as the bench opens it."""
    return serial.Serial(path, 250000, timeout=timeout)


def roundtrip(ser: serial.Serial, data: bytes) -> bytes:
    ser.write(data)
    return ser.read(len(data))


def ticks(ser: serial.Serial) -> int:
    """The ticks test firmware's 1 kHz tick count."""
    ser.write(b"T")
    r = ser.read(5)
    assert len(r) == 5 and r[:1] == b"T", r
    return int(struct.unpack("<I", r[1:])[0])


def wait_for_echo(path: str, timeout: float = 60.0) -> float:
    """Open the port and send probes until they come back (the app runs); seconds taken."""
    t0 = time.monotonic()
    with serial.Serial(path, 115200, timeout=0.2) as ser:
        got = b""
        while time.monotonic() - t0 < timeout:
            ser.write(b"probe")
            got += ser.read(64)
            if b"probe" in got:
                return time.monotonic() - t0
    raise AssertionError(f"no echo within {timeout} s (got {got!r})")


def run_command(register: Callable[[object], None], argv: list[str]) -> tuple[int, str]:
    """Run one subcommand as hil-bench's cli.main does: returns (exit code, error line)."""
    parser = argparse.ArgumentParser(prog="hil-bench")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0), ""
    except UserError as e:
        line = f"hil-bench: error: {e}"
        print(line, file=sys.stderr)
        return e.code, line


def read_hex(path: Path) -> dict[int, int]:
    """Intel HEX as {address: byte} (data records, extended addresses)."""
    mem: dict[int, int] = {}
    upper = 0
    for line in path.read_text().split():
        if not line.startswith(":"):
            continue
        raw = bytes.fromhex(line[1:])
        n, addr, kind = raw[0], (raw[1] << 8) | raw[2], raw[3]
        data = raw[4 : 4 + n]
        if kind == 0:
            for i, b in enumerate(data):
                mem[upper + addr + i] = b
        elif kind == 2:
            upper = int.from_bytes(data, "big") << 4
        elif kind == 4:
            upper = int.from_bytes(data, "big") << 16
    return mem
