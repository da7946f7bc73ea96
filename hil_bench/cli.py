"""The ``hil-bench`` command line: one subcommand per module, errors as one line."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys

from hil_bench.errors import UserError

# Modules that add a subcommand: each has register(subparsers) which adds its parser and
# sets ``func`` (args -> exit code) as the parser default.
COMMAND_MODULES = [
    "hil_bench.commands.sim",
    "hil_bench.commands.reproduce",
    "hil_bench.commands.run",
    "hil_bench.commands.compare",
    "hil_bench.commands.bench",
    "hil_bench.commands.sweep",
    "hil_bench.commands.push_limit",
    "hil_bench.commands.vmcu",
    "hil_bench.commands.flash",
    "hil_bench.commands.check_fw",
    "hil_bench.commands.export",
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like every user error
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hil-bench", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as e:
        print(f"hil-bench: error: {e}", file=sys.stderr)
        return e.code
    except OSError as e:  # a full disk or a failing device under the command: one line
        where = f"{e.filename}: " if e.filename else ""
        print(f"hil-bench: error: {where}{e.strerror or e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        _ignore_further_interrupts()
        print("hil-bench: interrupted", file=sys.stderr)
        return 130


def _ignore_further_interrupts() -> None:
    """The command is already stopping: a second SIGINT must not turn exit 130 into a
    traceback or a death by signal. pyarrow re-sends a SIGINT it caught during a call once
    the call returns, so one Ctrl-C can arrive twice; a KeyboardInterrupt raised before the
    handler is swapped is retried."""
    while True:
        try:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            return
        except KeyboardInterrupt:
            continue
