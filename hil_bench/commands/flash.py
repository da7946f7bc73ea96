"""``hil-bench flash``: write the firmware HEX to a board through its serial bootloader
(avrdude; the virtual MCU in bootloader mode is flashed the same way)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from hil_bench.boards import AVRDUDE_PART, BOARDS
from hil_bench.flash import DEFAULT_HEX, flash, prepare
from hil_bench.paths import rel


def register(sub: Any) -> None:
    p = sub.add_parser("flash", help="write the firmware to a board (avrdude)", description=__doc__)
    p.add_argument("--board", required=True, choices=sorted(BOARDS), help="the board")
    p.add_argument("--port", required=True, help="its serial port (or a virtual MCU's pty)")
    p.add_argument("--hex", type=Path, default=DEFAULT_HEX,
                   help=f"Intel HEX to write (default {rel(DEFAULT_HEX)})")
    p.add_argument("--avrdude", default="avrdude", help="avrdude executable (default: on PATH)")
    p.set_defaults(func=cmd_flash)


def cmd_flash(args: argparse.Namespace) -> int:
    b = BOARDS[args.board]
    prepare(args.board, args.port, args.hex, args.avrdude)  # one-line errors before anything
    print(
        f"hil-bench flash: {args.hex} -> {args.board} on {args.port} "
        f"(avrdude -c {b.programmer} -p {AVRDUDE_PART} -b {b.baud})",
        file=sys.stderr,
        flush=True,
    )
    res = flash(args.board, args.port, args.hex, avrdude=args.avrdude)
    size = f"{res.bytes_verified} bytes" if res.bytes_verified is not None else "flash"
    print(f"hil-bench flash: {size} written and verified in {res.seconds:.1f} s")
    return 0
