#!/usr/bin/env python3
"""The recoverable-push table of docs/results.md: ``hil-bench push-limit`` for every
controller at d = 0 and d = 2 (and, at d = 2, each one-step MPC with the delay-aware
predictor and the horizon MPC with the paper's, to tell the predictor's share from the
horizon's), the same seeds and tolerance for all. Writes the JSON of every search and
prints the markdown table with the ratios to the paper's one-step MPC at the same d, and
the bound the current limit alone puts on any controller (current_limit_bound).

    python scripts/push_limits.py [--seeds 4] [--tol 1] [--json docs/figures/push_limits.json]
        [--estimator kinematic] [--current observed] [--only 8,9]

``--estimator`` and ``--current`` set controller.toml's [estimator] kind and [lower] current
for every search (docs/controller.md); ``--only`` runs those rows of the table (0-based), so
each command stays short on a shared machine.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from hil_bench.config import CURRENT_KINDS, ESTIMATOR_KINDS, apply_values, load_run
from hil_bench.records import write_json
from hil_bench.sweep.pushlimit import current_limit_bound, push_limit

# (controller, d, predict_delay or None for the mode's default)
SEARCHES = [(c, d, None) for d in (0, 2) for c in ("mpc", "mpc+tdc", "hmpc", "hmpc+tdc")]
SEARCHES += [("mpc", 2, 2), ("mpc+tdc", 2, 2), ("hmpc", 2, 0), ("hmpc+tdc", 2, 0)]


def ratio(r: dict, base: dict[int, float]) -> str:
    """The search's limit over the paper's MPC's at the same d ("-" if not run)."""
    b = base.get(r["delay"])
    return "-" if b is None else f"{r['impulse_ns'] / b:.2f}"


def table(results: list[dict]) -> str:
    base = {r["delay"]: r["impulse_ns"] for r in results
            if r["controller"] == "mpc" and r["predict_delay"] == 0}
    lines = ["| controller | d | predictor assumes | survives [N s] | a seed falls at [N s] "
             "| / paper's MPC | at the limit: max \\|pitch\\| [deg] | estimate off by [deg] "
             "| max \\|torque\\| [N m] |", "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        w = r["at_limit"]
        lines.append(f"| {r['controller']} | {r['delay']} | {r['predict_delay']} | "
                     f"{r['impulse_ns']:.1f} | {r['falls_at_ns']:.1f} | "
                     f"{ratio(r, base)} | "
                     f"{w['max_abs_pitch_deg']:.1f} | {w['max_abs_est_error_deg']:.1f} | "
                     f"{w['max_abs_torque_nm']:.0f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--tol", type=float, default=1.0, help="N s")
    ap.add_argument("--json", type=Path, help="write every search's result here")
    ap.add_argument("--estimator", choices=ESTIMATOR_KINDS, default="complementary")
    ap.add_argument("--current", choices=CURRENT_KINDS, default="commanded")
    ap.add_argument("--only", help="comma-separated rows of the table to run (0-based)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    args = ap.parse_args()
    rows = range(len(SEARCHES)) if args.only is None else [int(i) for i in args.only.split(",")]
    values = {"estimator.kind": args.estimator, "lower.current": args.current}
    results = []
    for controller, d, pd in (SEARCHES[i] for i in rows):
        cfg = load_run("push", controller=controller, delay=d, predict_delay=pd)
        cfg = apply_values(cfg, values, "command line")
        results.append(push_limit(cfg, seeds=list(range(1, args.seeds + 1)), tol_ns=args.tol,
                                  workers=args.workers))
    bounds = {d: current_limit_bound(load_run("push", delay=d)) for d in (0, 2)}
    if args.json:
        write_json(args.json, {"seeds": args.seeds, "tol_ns": args.tol, "searches": results,
                               "current_limit_bound_ns": bounds, "estimator": args.estimator,
                               "current": args.current})
    print(table(results))
    print("under the current limit alone no controller recovers from more than "
          + ", ".join(f"{v:,.0f} N s at d = {d}" for d, v in bounds.items())
          + " (linearised plant; the duty limit lowers it)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
