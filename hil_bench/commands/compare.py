"""``hil-bench compare``: the paper's Fig. 15 check. One scenario as SIL (host build of the
core), HIL lockstep and HIL real time (the firmware in the virtual MCU); the largest
differences between each pair of runs in pitch, duty and torque demand."""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path
from typing import Any

import numpy as np

from hil_bench.commands.common import add_run_options, load
from hil_bench.link.protocol import DUTY_FULL_SCALE
from hil_bench.records import write_json


def register(sub: Any) -> None:
    p = sub.add_parser("compare", help="SIL vs HIL lockstep vs HIL real time",
                       description=__doc__)
    add_run_options(p)
    p.set_defaults(func=cmd_compare, duration=None)


def differences(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Largest differences over the samples both runs answered (a deadline miss has no
    firmware answer: its command was held)."""
    n = min(len(a), len(b))
    a, b = a[:n], b[:n]
    ok = (a["missed"] == 0) & (b["missed"] == 0)
    duty = np.abs(a["duty_l"][ok].astype(float) - b["duty_l"][ok].astype(float)) / DUTY_FULL_SCALE
    torque = np.abs(a["tau_cmd"][ok].astype(float) - b["tau_cmd"][ok].astype(float))
    return {
        "max_abs_pitch_diff_rad": float(np.max(np.abs(a["pitch"] - b["pitch"]), initial=0.0)),
        "max_abs_duty_diff": float(np.max(duty, initial=0.0)),
        "max_abs_torque_diff_nm": float(np.max(torque, initial=0.0)),
        "samples": n,
        "samples_compared": int(ok.sum()),
    }


def cmd_compare(args: argparse.Namespace) -> int:
    from hil_bench.api import run_config

    run = load(args, duration=5.0)
    out = args.out or Path("runs") / f"compare-{run.name}"
    arrays: dict[str, np.ndarray] = {}
    runs: dict[str, dict[str, Any]] = {}
    res = run_config(run, target="sil", out=out / "sil")
    arrays["sil"] = res.arrays
    runs["sil"] = {"deadline_misses": 0, "fell": res.summary["fell"], "recording": str(res.dir)}
    for mode in ("lockstep", "realtime"):
        res = run_config(run, target="vmcu", mode=mode, out=out / mode)
        s = res.summary
        arrays[f"hil-{mode}"] = res.arrays
        runs[f"hil-{mode}"] = {"deadline_misses": s["deadline_misses"], "fell": s["fell"],
                               "lateness_us_p99": s["lateness_us"]["p99"],
                               "recording": str(res.dir)}
    pairs = [{"a": a, "b": b, **differences(arrays[a], arrays[b])}
             for a, b in itertools.combinations(arrays, 2)]
    print(f"{run.name}, {run.scenario.controller.mode}, {run.steps} samples, seed "
          f"{run.scenario.seed}")
    for name, r in runs.items():
        print(f"  {name:13s} deadline misses {r['deadline_misses']}, fell {r['fell']}")
    print(f"  {'pair':28s} {'max |d pitch| [rad]':>20s} {'max |d duty|':>13s} "
          f"{'max |d torque| [N m]':>21s}")
    for p in pairs:
        print(f"  {p['a'] + ' vs ' + p['b']:28s} {p['max_abs_pitch_diff_rad']:20.3g} "
              f"{p['max_abs_duty_diff']:13.3g} {p['max_abs_torque_diff_nm']:21.3g}")
    result = {"scenario": run.name, "steps": run.steps, "runs": runs, "pairs": pairs}
    write_json(out / "compare.json", result)
    if args.json:
        write_json(args.json, result)
    return 0
