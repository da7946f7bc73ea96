#!/usr/bin/env python3
"""The horizon MPC's sub-optimality table of docs/controller.md: the core's fixed-point
solver (the same C code the firmware runs, through hil_bench.core.QpSolver) against the
exact QP solution (BVLS, scipy) for 1..20 iterations and 255:

- warm-started as a control step does, along the QPs of a ride: hmpc, d = 2, push
  scenario with a 120 N s push, 8 s;
- from a cold start (the plan 0) on random QPs whose box binds in about half of them.

    python scripts/hmpc_suboptimality.py [--random 400]
"""

from __future__ import annotations

import argparse

from hil_bench import hmpc
from hil_bench import hmpc_check as hc
from hil_bench.config import apply_values, load_run

ITERATIONS = [*range(1, 21), 255]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--random", type=int, default=400, help="random QPs")
    args = ap.parse_args()
    run = apply_values(load_run("push", controller="hmpc"),
                       {"push.force_n": 1200.0, "push.duration_s": 0.1}, "suboptimality")
    params, ride = hc.ride(run)
    design = hmpc.design(params, run.controller.hmpc)
    rand = hc.random_instances(params, args.random)
    best_ride, best_rand = hc.exact(design, ride), hc.exact(design, rand)
    share = hc.suboptimality(design, rand, best_rand, best_rand)["active"]
    print(f"ride: {len(ride)} QPs; random: {len(rand)} QPs, the box binds in {100 * share:.0f} "
          f"%; L / mu = {design.condition[0]:.0f}, preconditioned {design.condition[1]:.0f}, "
          f"config iterations {design.iterations}\n")
    print("| iterations | ride, warm: \\|du\\| median / max [N m] | cost excess median "
          "| random, cold: \\|du\\| median / max [N m] | cost excess median / max |")
    print("|---|---|---|---|---|")
    for n in ITERATIONS:
        w = hc.suboptimality(design, ride, hc.replay(params, ride, n), best_ride)
        c = hc.suboptimality(design, rand, hc.replay(params, rand, n, warm=False), best_rand)
        print(f"| {n} | {w['du_p50_nm']:.2f} / {w['du_max_nm']:.1f} | {w['gap_p50']:.2e} "
              f"| {c['du_p50_nm']:.2f} / {c['du_max_nm']:.1f} | {c['gap_p50']:.2e} / "
              f"{c['gap_max']:.2e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
