"""``hil-bench push-limit``: the largest push (a 0.1 s horizontal pulse at the body's COG) a
controller survives with every seed, by bisection over SIL runs on the sweep engine (with
``--elf``: lockstep runs of that firmware in the virtual MCU)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from hil_bench.config import CONTROLLER_MODES, load_run
from hil_bench.errors import UserError
from hil_bench.firmware import foreign_elf
from hil_bench.firmware import label as firmware_label
from hil_bench.records import write_json
from hil_bench.rundir import check_out_file


def register(sub: Any) -> None:
    p = sub.add_parser("push-limit", help="the largest push a controller survives (bisection)",
                       description=__doc__)
    p.add_argument("--controller", choices=CONTROLLER_MODES, default="mpc+tdc")
    p.add_argument("--scenario", default="push", help="the base scenario (its [push] time)")
    p.add_argument("--delay", type=int, help="plant motor delay d [samples]")
    p.add_argument("--predict-delay", type=int, help="delay the MPC predictor assumes")
    p.add_argument("--duration", type=float, help="run length [s] (default: the scenario's)")
    p.add_argument("--seeds", type=int, default=4, help="seeds 1..N, every one must stay up")
    p.add_argument("--tol", type=float, default=1.0, help="bisection tolerance [N s]")
    p.add_argument("--workers", type=int,
                   help="worker processes of a local cluster (default for SIL: none, the "
                        "seeds run as lanes in this process; for --elf: the CPU count)")
    p.add_argument("--scheduler", help="an existing Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--elf", type=Path,
                   help="a foreign firmware ELF: its limit, in the virtual MCU (lockstep)")
    p.add_argument("--json", type=Path, help="write the result as JSON to this path")
    p.set_defaults(func=cmd_push_limit)


def cmd_push_limit(args: argparse.Namespace) -> int:
    from hil_bench.sweep.pushlimit import push_limit

    if args.json is not None:
        check_out_file(args.json, "--json")
    if args.seeds < 1:
        raise UserError(f"--seeds {args.seeds}: must be at least 1")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: must be at least 1")
    elf = None if args.elf is None else foreign_elf(args.elf).elf
    cfg = load_run(args.scenario, controller=args.controller, delay=args.delay,
                   predict_delay=args.predict_delay, duration_s=args.duration)
    r = push_limit(cfg, seeds=list(range(1, args.seeds + 1)), tol_ns=args.tol,
                   workers=args.workers, scheduler=args.scheduler,
                   elf=elf)
    what = (firmware_label(r) or
            f"{r['controller']}, d = {r['delay']}, predict_delay {r['predict_delay']}")
    if elf is not None:
        what += f", d = {r['delay']}"
    print(f"push-limit: {what}: survives {r['impulse_ns']:.2f} N s with {args.seeds} seeds "
          f"(a seed falls at {r['falls_at_ns']:.2f}); {r['runs']} runs")
    w = r["at_limit"]
    print(f"push-limit: at the limit, worst seed: max |pitch| {w['max_abs_pitch_deg']:.2f} deg, "
          f"estimate off by up to {w['max_abs_est_error_deg']:.2f} deg, max |torque| "
          f"{w['max_abs_torque_nm']:.0f} N m, {w['saturated_steps']} steps clipped by the "
          "motors' limits")
    if args.json is not None:
        write_json(args.json, r)
    return 0
