"""``hil-bench sim``: a software-in-the-loop run (Python plant + host build of the C core)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from hil_bench.config import CONTROLLER_MODES, load_run
from hil_bench.records import write_json


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Options every kind of run takes (sim here; the HIL run adds its own)."""
    p.add_argument("--scenario", default="paper-delay2", help="name in config/scenarios/ or a path")
    p.add_argument("--controller", choices=CONTROLLER_MODES, help="override the scenario's mode")
    p.add_argument("--delay", type=int, help="plant motor delay d [samples]")
    p.add_argument("--predict-delay", type=int, help="delay the MPC predictor assumes [samples]")
    p.add_argument("--duration", type=float, help="run length [s]")
    p.add_argument("--seed", type=int, help="sensor noise seed")
    p.add_argument("--out", type=Path,
                   help="run directory to write (arrays.npy, recording.rrd, summary.json, ...)")
    p.add_argument("--json", type=Path, help="write the summary as JSON to this path")


def register(sub: Any) -> None:
    p = sub.add_parser("sim", help="software-in-the-loop run", description=__doc__)
    add_run_options(p)
    p.set_defaults(func=cmd_sim)


def print_summary(s: dict[str, Any]) -> None:
    fell = f"FELL at {s['fall_time_s']:.2f} s" if s["fell"] else "stayed up"
    print(
        f"{s['scenario']} [{s['controller']}, d={s['delay_samples']}, {s['target']}]: "
        f"{s['steps']} steps, {s['duration_s']:.2f} s, {fell}; "
        f"max |pitch| {s['max_abs_pitch_deg']:.3f} deg (rms {s['rms_pitch_deg']:.3f}), "
        f"max |torque| {s['max_abs_torque_nm']:.1f} N m, max |duty| {s['max_abs_duty']:.3f}"
    )


def cmd_sim(args: argparse.Namespace) -> int:
    from hil_bench.sil import run_sil  # after argument parsing: numpy import is not free

    run = load_run(
        args.scenario,
        controller=args.controller,
        delay=args.delay,
        duration_s=args.duration,
        seed=args.seed,
        predict_delay=args.predict_delay,
    )
    _, summary = run_sil(run, args.out)
    print_summary(summary)
    if args.out:
        print(f"recording: {args.out}/arrays.npy (hil_bench.records.load_arrays reads it); "
              f"open it in rerun: hil-bench replay {args.out}")
    if args.json:
        write_json(args.json, summary)
    return 0
