"""``hil-bench sweep SPEC.toml``: a grid of configurations x seeds on Dask (a LocalCluster on
this machine, or an existing scheduler), one Parquet row per point; a second run of the same
spec into the same directory computes only the points not done yet (docs/sweeps.md)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from hil_bench.records import write_json
from hil_bench.rundir import check_out_file
from hil_bench.runner.stop import exit_code


def register(sub: Any) -> None:
    p = sub.add_parser("sweep", help="a grid x seeds of runs on Dask: results.parquet",
                       description=__doc__)
    p.add_argument("spec", type=Path, help="the sweep's TOML spec ([sweep], [grid])")
    p.add_argument("--workers", type=int, help="worker processes (default: the CPU count)")
    p.add_argument("--scheduler", help="an existing Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--out", type=Path, help="the sweep's directory (default runs/sweep-SPEC)")
    p.add_argument("--json", type=Path, help="also write the sweep's summary here")
    p.add_argument("--no-resume", action="store_true",
                   help="compute every point again (default: only those not yet done)")
    p.add_argument("--record", action="store_true",
                   help="write each point's run directory under DIR/points/")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    from hil_bench.sweep.driver import run_sweep

    if args.json is not None:
        check_out_file(args.json, "--json")
    s = run_sweep(args.spec, workers=args.workers, scheduler=args.scheduler, out=args.out,
                  resume=not args.no_resume, record=args.record)
    rate = f"{s['steps_per_s']:,.0f}" if s["steps_per_s"] else "-"
    where = ("in this process (too small for a cluster)" if s["engine"] == "local" else
             f"on {s['workers']} workers ({s['scheduler'] or 'none started'})")
    print(f"sweep: {s['points']} points: {s['computed']} computed ({s['failed']} failed), "
          f"{s['skipped']} already done; {s['wall_s']:.1f} s {where}, {rate} plant steps/s")
    print(f"results: {s['results']}")
    if s["stopped_by"]:
        print(f"stopped by {s['stopped_by']}: the same command computes the rest")
    if args.json is not None:
        write_json(args.json, s)
    return exit_code(s["stopped_by"])
