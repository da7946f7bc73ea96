"""``hil-bench compare``: the paper's Fig. 15 check. One scenario as SIL (host build of the
core), HIL lockstep and HIL real time (the firmware in the virtual MCU); the largest
differences between each pair of runs in pitch, duty and torque demand."""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path
from typing import Any

import numpy as np

from hil_bench.commands.common import add_run_options, check_outputs, load
from hil_bench.link.protocol import DUTY_FULL_SCALE
from hil_bench.records import write_json
from hil_bench.rundir import claim_dir, default_run_dir
from hil_bench.runner.stop import StopSignals
from hil_bench.runner.stop import exit_code as stop_exit_code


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


KINDS = (("sil", "sil", None), ("hil-lockstep", "vmcu", "lockstep"),
         ("hil-realtime", "vmcu", "realtime"))  # (name, target, pacing); sub-directory: pacing
SUBDIRS = tuple(pacing or target for _, target, pacing in KINDS)


def is_finished_compare(path: Path) -> bool:
    """A directory hil-bench compare finished: compare.json and its three run directories."""
    names = {p.name for p in path.iterdir()}
    return (path / "compare.json").is_file() and names <= {"compare.json", *SUBDIRS}


def cmd_compare(args: argparse.Namespace) -> int:
    from hil_bench.api import check_steps, run_config

    run = load(args, duration=5.0)
    check_steps(run)
    check_outputs(args)
    out = (claim_dir(args.out, args.force, is_finished_compare, ("compare.json", *SUBDIRS))
           if args.out else default_run_dir(run.name, "compare"))
    arrays: dict[str, np.ndarray] = {}
    runs: dict[str, dict[str, Any]] = {}
    with StopSignals():  # a signal ends the run under way and the comparison
        for (name, target, pacing), sub in zip(KINDS, SUBDIRS, strict=True):
            res = run_config(run, target=target, pacing=pacing, out=out / sub)
            s = res.summary
            arrays[name] = res.arrays
            runs[name] = {"deadline_misses": s.get("deadline_misses", 0), "fell": s["fell"],
                          "lateness_us_p99": s["lateness_us"]["p99"] if pacing else None,
                          "recording": str(res.dir), "stopped_by": s["stopped_by"]}
            if s["stopped_by"]:
                break
    pairs = [{"a": a, "b": b, **differences(arrays[a], arrays[b])}
             for a, b in itertools.combinations(arrays, 2)]
    _print(run, runs, pairs)
    stopped = next((r["stopped_by"] for r in runs.values() if r["stopped_by"]), None)
    result = {"scenario": run.name, "steps": run.steps, "runs": runs, "pairs": pairs,
              "stopped_by": stopped}
    write_json(out / "compare.json", result)
    if args.json:
        write_json(args.json, result)
    print(f"written: {out}/compare.json")
    return stop_exit_code(stopped)


def _print(run: Any, runs: dict[str, dict[str, Any]], pairs: list[dict[str, Any]]) -> None:
    print(f"{run.name}, {run.scenario.controller.mode}, {run.steps} samples, seed "
          f"{run.scenario.seed}")
    for name, r in runs.items():
        stopped = f", stopped by {r['stopped_by']}" if r["stopped_by"] else ""
        print(f"  {name:13s} deadline misses {r['deadline_misses']}, fell {r['fell']}{stopped}")
    print(f"  {'pair':28s} {'max |d pitch| [rad]':>20s} {'max |d duty|':>13s} "
          f"{'max |d torque| [N m]':>21s}")
    for p in pairs:
        print(f"  {p['a'] + ' vs ' + p['b']:28s} {p['max_abs_pitch_diff_rad']:20.3g} "
              f"{p['max_abs_duty_diff']:13.3g} {p['max_abs_torque_diff_nm']:21.3g}")
