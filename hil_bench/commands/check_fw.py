"""``hil-bench check-fw ELF`` or ``--port DEV``: the conformance suite for any firmware that
claims docs/protocol.md (docs/check-fw.md): one PASS/FAIL/SKIP line per check, then the
count; exit 0 when every check passed or was skipped, 3 when one failed."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from hil_bench.commands.common import EXPECTATION_FAILED
from hil_bench.errors import RunError
from hil_bench.link.protocol import DEFAULT_BAUD
from hil_bench.rundir import check_out_file, write_text
from hil_bench.runner import stop


def register(sub: Any) -> None:
    p = sub.add_parser("check-fw", help="conformance checks of a firmware (ELF or board)",
                       description=__doc__)
    p.add_argument("elf", nargs="?", type=Path, help="firmware ELF, run in the virtual MCU")
    p.add_argument("--port", help="a board running its firmware, instead of an ELF")
    p.add_argument("--baud", type=int, default=DEFAULT_BAUD,
                   help=f"the link's rate (default {DEFAULT_BAUD})")
    p.add_argument("--junit", type=Path, help="write a JUnit XML report (one testcase a check)")
    p.set_defaults(func=cmd_check_fw)


def cmd_check_fw(args: argparse.Namespace) -> int:
    from hil_bench.checkfw import FAIL, Result, check_firmware, summary_line

    if args.junit is not None:
        check_out_file(args.junit, "--junit")
    results: list[Result] = []

    def show(r: Result) -> None:
        print(r.line(), flush=True)
        results.append(r)

    try:
        with stop.StopSignals():  # a signal ends the suite between two checks
            check_firmware(args.elf, args.port, args.baud, on_result=show)
    except (RunError, OSError) as e:  # the virtual MCU died, the board went away: the
        _write_junit(args, results, str(e))  # checks done are reported all the same
        raise
    _write_junit(args, results)
    print(summary_line(results))
    if stop.requested():
        print(f"check-fw: stopped by {stop.requested()} after {len(results)} checks")
        return stop.exit_code(stop.requested())
    return EXPECTATION_FAILED if any(r.outcome == FAIL for r in results) else 0


def _write_junit(args: argparse.Namespace, results: list[Any], error: str | None = None
                 ) -> None:
    from hil_bench.checkfw import junit_xml

    if args.junit is not None:
        where = str(args.elf) if args.elf is not None else args.port
        write_text(args.junit, junit_xml(results, where, error).decode())
