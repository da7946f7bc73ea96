"""``hil-bench vmcu``: the firmware (or a board's bootloader) in the virtual MCU, standalone,
its UART0 on a pty behind a fixed symlink, until Ctrl-C (docs/vmcu.md).

Stopped by a signal (SIGINT, SIGTERM, SIGHUP: to this command or to hil-vmcu itself) it
says so and exits 128 + n, as every command does (README.md's exit codes)."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import Any

from hil_bench.boards import BOARDS
from hil_bench.errors import UserError
from hil_bench.link.protocol import DEFAULT_BAUD
from hil_bench.paths import rel
from hil_bench.runner import stop
from hil_bench.runner.pacing import PACINGS
from hil_bench.vmcu import DEFAULT_ELF, VirtualMCU

DEFAULT_LINK = Path("/tmp/hil-bench-vmcu")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "vmcu",
        help="run the firmware in the virtual MCU (simavr), UART0 on a pty",
        description=__doc__,
    )
    what = p.add_mutually_exclusive_group()
    what.add_argument("--elf", type=Path, help=f"firmware ELF (default: {rel(DEFAULT_ELF)})")
    what.add_argument(
        "--bootloader",
        choices=sorted(BOARDS),
        help="start with this board's bootloader and empty application flash, "
        "ready for hil-bench flash",
    )
    p.add_argument("--link", type=Path, default=DEFAULT_LINK,
                   help=f"symlink to the pty (default {DEFAULT_LINK})")
    p.add_argument(
        "--mode",
        choices=PACINGS,
        help="lockstep (fast, for CI) or realtime; default lockstep, realtime with --bootloader",
    )
    p.add_argument("--baud", type=int,
                   help="the rate its clients open the port at: a firmware whose UART runs at "
                   f"another is refused (default {DEFAULT_BAUD}, what hil-bench run --port "
                   "uses; not with --bootloader, whose rate is the board's)")
    p.add_argument("--vcd", type=Path, help="write a VCD trace (UART0 bytes, ports B, C, D)")
    p.add_argument("--gdb", type=int, metavar="PORT", help="GDB server on PORT (starts halted)")
    p.add_argument("--gdb-host", metavar="HOST",
                   help="address the GDB server listens on (default 127.0.0.1; it has no "
                   "authentication)")
    p.add_argument(
        "--step-ms",
        type=float,
        help="lockstep: emulated time from one burst of input to the next (default 10)",
    )
    p.add_argument("--flash-out", type=Path, help="save the flash as Intel HEX on exit")
    p.add_argument("--profile", type=Path,
                   help="write the control step's cycles by stage (the firmware's marks in "
                   "GPIOR0), one step a line")
    p.add_argument("-v", "--verbose", action="store_true", help="show simavr's messages")
    p.set_defaults(func=cmd_vmcu)


def cmd_vmcu(args: argparse.Namespace) -> int:
    if args.gdb_host is not None and args.gdb is None:
        raise UserError("--gdb-host needs --gdb PORT")
    baud = _baud(args)
    mcu = VirtualMCU(
        elf=args.elf,
        bootloader=args.bootloader,
        link=args.link,
        pacing=args.mode,
        vcd=args.vcd,
        gdb_port=args.gdb,
        gdb_host=args.gdb_host,
        step_ms=args.step_ms,
        baud=baud,
        flash_out=args.flash_out,
        profile=args.profile,
        verbose=args.verbose,
        echo_stderr=args.verbose,
    )
    # A signal is only noted (stop.StopSignals): the loop below sees it within a poll and
    # leaving the with block stops hil-vmcu, which writes its report and its files.
    with stop.StopSignals(), mcu:
        _announce(args, mcu)
        while stop.requested() is None and not mcu.exited(timeout=0.1):
            pass
        if stop.requested() is None:
            mcu.wait()  # it ended by itself: raises if it failed
    if mcu.report is not None:
        print(f"hil-bench vmcu: {mcu.report.line}", file=sys.stderr)
    by = signal.Signals[stopped] if (stopped := stop.requested()) else mcu.stopped_by
    if by is None:
        return 0
    print(f"hil-bench vmcu: stopped by signal {int(by)} ({by.name})", file=sys.stderr)
    return stop.exit_code(by.name)


def _baud(args: argparse.Namespace) -> int | None:
    """The rate the firmware's UART is checked against: --baud, the bench's default for an
    ELF; none for a bootloader (it talks at the board's rate, the application at its own)."""
    if args.bootloader is not None:
        if args.baud is not None:
            raise UserError(f"--baud {args.baud}: not with --bootloader (it talks at "
                            f"{BOARDS[args.bootloader].baud} baud, the application it starts "
                            "at its own rate)")
        return None
    if args.baud is not None and args.baud <= 0:
        raise UserError(f"--baud {args.baud}: must be a positive number of bits per second")
    return DEFAULT_BAUD if args.baud is None else args.baud


def _announce(args: argparse.Namespace, mcu: VirtualMCU) -> None:
    """The port on stdout (for scripts), what runs where on stderr."""
    what = (
        f"bootloader {args.bootloader} ({BOARDS[args.bootloader].baud} baud)"
        if args.bootloader
        else f"{mcu.elf} (its UART checked at {mcu.baud} baud)"
    )
    print(mcu.port, flush=True)
    print(
        f"hil-bench vmcu: {what} on {mcu.port} -> {mcu.pty}, "
        f"{args.mode or ('realtime' if args.bootloader else 'lockstep')}; "
        "Ctrl-C stops it",
        file=sys.stderr,
        flush=True,
    )
    if mcu.gdb_address is not None:
        print(f"hil-bench vmcu: GDB server on {mcu.gdb_address}, the AVR halted until gdb "
              f"continues it (avr-gdb ELF -ex 'target remote {mcu.gdb_address}')",
              file=sys.stderr, flush=True)
