"""``hil-bench flash``: write the firmware HEX to a board through its serial bootloader.

Runs avrdude with the programmer, part and baud rate of the board (hil_bench.boards;
arguments as a list, never through a shell). The virtual MCU in bootloader mode
(``hil-bench vmcu --bootloader uno``) is flashed the same way, which is how CI tests this
command. The command line is hil_bench.commands.flash.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from hil_bench.boards import AVRDUDE_PART, BOARDS
from hil_bench.errors import RunError, UserError
from hil_bench.paths import FIRMWARE_DIR, rel

DEFAULT_HEX = FIRMWARE_DIR / "build" / "avr" / "hil_fw.hex"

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
    up (``read from file ... failed``, ``unable to open programmer``), the error before it
    that says why (the first of them: later ones may be details) comes first.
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
    causes = [ln for ln in lines[:-1] if re.search(r"error|not in sync|not responding", ln, re.I)]
    return f"{short(causes[0])}; {last}" if causes else last


def avrdude_command(avrdude: str, board: str, port: str, hex_path: Path) -> list[str]:
    b = BOARDS[board]
    return [
        avrdude,
        "-c",
        b.programmer,
        "-p",
        AVRDUDE_PART,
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
                f"the firmware is not built: {rel(DEFAULT_HEX)} is missing "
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
