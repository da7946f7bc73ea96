"""``hil-bench flash``: write the firmware HEX to a board through its serial bootloader.

Runs avrdude with the programmer, part and baud rate of the board (arguments as a list,
never through a shell). The virtual MCU in bootloader mode (``hil-bench vmcu
--bootloader uno``) is flashed the same way, which is how CI tests this command.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil_bench.errors import RunError, UserError
from hil_bench.vmcu import _rel

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_HEX = ROOT / "firmware" / "build" / "avr" / "hil_fw.hex"
PART = "m328p"


@dataclass(frozen=True)
class Board:
    programmer: str
    baud: int
    bootloader: str


BOARDS: dict[str, Board] = {
    "uno": Board("arduino", 115200, "optiboot"),
    "nano": Board("arduino", 115200, "optiboot (new bootloader)"),
    "nano-old": Board("arduino", 57600, "ATmegaBOOT (old bootloader)"),
}

# avrdude lines that say nothing about why it failed.
_NOISE = (
    re.compile(r"^avrdude( done)?\.?\s+Thank you\.?$"),
    re.compile(r"^avrdude done"),
    re.compile(r"ioctl\(\"?TIOCM"),  # no modem lines on a pty: harmless
    re.compile(r"^(Reading|Writing) \|"),
    re.compile(r"^avrdude: safemode"),
)


@dataclass(frozen=True)
class FlashResult:
    board: str
    port: str
    hex: Path
    bytes_verified: int | None
    seconds: float
    output: str


def last_meaningful_line(text: str) -> str:
    """avrdude's last words that say something, as one line.

    Its farewell and the pty's modem-line noise are skipped; when the last line only sums
    up (``read from file ... failed``, ``unable to open programmer``), the line before it,
    which says why, comes first.
    """
    lines = [
        ln.strip()
        for ln in text.splitlines()
        if ln.strip() and not any(p.search(ln.strip()) for p in _NOISE)
    ]
    if not lines:
        return "no output"

    def short(line: str) -> str:
        return re.sub(r"^avrdude( OS)?( error| warning)?:\s*", "", line)

    last = short(lines[-1])
    if len(lines) >= 2 and re.search(r"error|not in sync|not responding", lines[-2], re.I):
        return f"{short(lines[-2])}; {last}"
    return last


def avrdude_command(avrdude: str, board: str, port: str, hex_path: Path) -> list[str]:
    b = BOARDS[board]
    return [
        avrdude,
        "-c",
        b.programmer,
        "-p",
        PART,
        "-P",
        port,
        "-b",
        str(b.baud),
        "-U",
        f"flash:w:{hex_path}:i",
    ]


def _check_hex(hex_path: Path) -> None:
    if not hex_path.exists():
        if hex_path.resolve() == DEFAULT_HEX.resolve():
            raise UserError(
                f"the firmware is not built: {_rel(DEFAULT_HEX)} is missing "
                "(build it: make -C firmware avr)"
            )
        raise UserError(f"HEX file not found: {hex_path}")
    if not hex_path.is_file():
        raise UserError(f"not a file: {hex_path}")
    with open(hex_path, "rb") as f:
        head = f.read(64).lstrip()
    if not head.startswith(b":"):
        raise UserError(f"{hex_path} is not an Intel HEX file")


def prepare(
    board: str,
    port: str,
    hex_path: str | os.PathLike[str] | None = None,
    avrdude: str | None = None,
) -> list[str]:
    """Check avrdude, the port and the HEX; returns the avrdude command (a list)."""
    if board not in BOARDS:
        raise UserError(f"unknown board {board!r} ({', '.join(BOARDS)})")
    exe = shutil.which(avrdude or "avrdude")
    if exe is None:
        raise UserError(f"avrdude not found: {avrdude or 'avrdude'} (apt-get install avrdude)")
    if not os.path.exists(port):
        raise UserError(f"port not found: {port} (board plugged in? virtual MCU running?)")
    hex_file = Path(hex_path) if hex_path is not None else DEFAULT_HEX
    _check_hex(hex_file)
    return avrdude_command(exe, board, port, hex_file)


def flash(
    board: str,
    port: str,
    hex_path: str | os.PathLike[str] | None = None,
    *,
    avrdude: str | None = None,
    timeout: float = 180.0,
) -> FlashResult:
    """Write and verify ``hex_path`` on the board at ``port``; raises UserError/RunError."""
    cmd = prepare(board, port, hex_path, avrdude)
    t0 = time.monotonic()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, errors="replace", timeout=timeout)
    except subprocess.TimeoutExpired as e:
        raise RunError(f"avrdude did not finish within {timeout:g} s on {port}") from e
    seconds = time.monotonic() - t0
    out = (r.stdout or "") + (r.stderr or "")
    if r.returncode != 0:
        raise RunError(f"avrdude failed (exit {r.returncode}): {last_meaningful_line(out)}")
    m = re.search(r"(\d+) bytes of flash verified", out)
    return FlashResult(
        board=board,
        port=port,
        hex=Path(cmd[-1].removeprefix("flash:w:").removesuffix(":i")),
        bytes_verified=int(m[1]) if m else None,
        seconds=seconds,
        output=out,
    )


def register(sub: Any) -> None:
    p = sub.add_parser("flash", help="write the firmware to a board (avrdude)", description=__doc__)
    p.add_argument("--board", required=True, choices=sorted(BOARDS), help="the board")
    p.add_argument("--port", required=True, help="its serial port (or a virtual MCU's pty)")
    p.add_argument(
        "--hex",
        type=Path,
        default=DEFAULT_HEX,
        help=f"Intel HEX to write (default {_rel(DEFAULT_HEX)})",
    )
    p.add_argument("--avrdude", default="avrdude", help="avrdude executable (default: on PATH)")
    p.set_defaults(func=cmd_flash)


def cmd_flash(args: argparse.Namespace) -> int:
    b = BOARDS[args.board]
    prepare(args.board, args.port, args.hex, args.avrdude)  # one-line errors before anything
    print(
        f"hil-bench flash: {args.hex} -> {args.board} on {args.port} "
        f"(avrdude -c {b.programmer} -p {PART} -b {b.baud})",
        file=sys.stderr,
        flush=True,
    )
    res = flash(args.board, args.port, args.hex, avrdude=args.avrdude)
    size = f"{res.bytes_verified} bytes" if res.bytes_verified is not None else "flash"
    print(f"hil-bench flash: {size} written and verified in {res.seconds:.1f} s")
    return 0
