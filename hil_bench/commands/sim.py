"""``hil-bench sim``: a software-in-the-loop run (Python plant + host build of the C core)."""

from __future__ import annotations

import argparse
from typing import Any

from hil_bench.commands.common import (
    add_run_options,
    check_outputs,
    exit_code,
    load,
    print_summary,
    replay_command,
)
from hil_bench.records import write_json


def register(sub: Any) -> None:
    p = sub.add_parser("sim", help="software-in-the-loop run", description=__doc__)
    add_run_options(p)
    p.set_defaults(func=cmd_sim)


def cmd_sim(args: argparse.Namespace) -> int:
    from hil_bench.api import run_config  # after argument parsing: numpy is not free

    check_outputs(args)
    res = run_config(load(args), target="sil", out=args.out, force=args.force)
    print_summary(res.summary)
    if args.out:
        print(f"recording: {args.out}/arrays.npy (hil_bench.records.load_arrays reads it); "
              f"open it in rerun: {replay_command(args.out)}")
    if args.json:
        write_json(args.json, res.summary)
    return exit_code(res.summary)
