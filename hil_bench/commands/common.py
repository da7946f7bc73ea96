"""What the run commands share: their options, and how a summary is printed."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path
from typing import Any

from hil_bench import expect
from hil_bench.config import CONTROLLER_MODES, RunConfig, load_run
from hil_bench.firmware import label as firmware_label
from hil_bench.rundir import check_out_file
from hil_bench.runner.stop import exit_code as stop_exit_code

EXPECTATION_FAILED = 3  # the run ran, and its [expect] says it did not do what it should


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Options every kind of run takes (sim here; the HIL run adds its own)."""
    p.add_argument("--scenario", default="paper-delay2", help="name in config/scenarios/ or a path")
    p.add_argument("--controller", choices=CONTROLLER_MODES, help="override the scenario's mode")
    p.add_argument("--delay", type=int, help="plant motor delay d [samples]")
    p.add_argument("--predict-delay", type=int, help="delay the MPC predictor assumes [samples]")
    p.add_argument("--duration", type=float, help="run length [s]")
    p.add_argument("--seed", type=int, help="sensor noise seed")
    p.add_argument("--out", type=Path,
                   help="run directory to create (arrays.npy, recording.rrd, summary.json, ...)")
    p.add_argument("--force", action="store_true",
                   help="--out may be a finished run's directory: replace that run")
    p.add_argument("--json", type=Path, help="write the summary as JSON to this path")


def check_outputs(args: argparse.Namespace) -> None:
    """--json is written at the end: check it can be, before any work."""
    if args.json is not None:
        check_out_file(args.json, "--json")


def replay_command(run_dir: Path) -> str:
    """The command that opens a run's recording, quoted so it can be pasted into a shell."""
    return f"hil-bench replay {shlex.quote(str(run_dir))}"


def load(args: argparse.Namespace, duration: float | None = None) -> RunConfig:
    """The scenario of ``args`` with its overrides (``duration`` when --duration is absent)."""
    return load_run(args.scenario, controller=args.controller, delay=args.delay,
                    predict_delay=args.predict_delay, seed=args.seed,
                    duration_s=args.duration if args.duration is not None else duration)


def print_summary(s: dict[str, Any]) -> None:
    fell = f"FELL at {s['fall_time_s']:.2f} s" if s["fell"] else "stayed up"
    what = firmware_label(s) or s["controller"]  # foreign firmware: not the scenario's
    print(
        f"{s['scenario']} [{what}, d={s['delay_samples']}, {s['target']}]: "
        f"{s['steps']} steps, {s['duration_s']:.2f} s, {fell}; "
        f"max |pitch| {s['max_abs_pitch_deg']:.3f} deg (rms {s['rms_pitch_deg']:.3f}), "
        f"max |torque| {s['max_abs_torque_nm']:.1f} N m, max |duty| {s['max_abs_duty']:.3f}"
    )
    if s.get("stopped_by"):
        print(f"stopped by {s['stopped_by']} after {s['steps']} steps")
    for e in s.get("events", ()):
        print(_event_line(e))
    for r in s.get("expectations", ()):
        print(expect.line(r))


def _event_line(e: dict[str, Any]) -> str:
    head = f"event {e['index']} at {e['t_s']:g} s (sample {e['sample']}): {e['what']}"
    if e["skipped"]:
        return f"{head}: skipped, {e['skipped']}"
    if not e["fired"]:
        return f"{head}: not reached (the run ended first)"
    fs = e.get("failsafe_ms", "-")
    if fs != "-":
        return f"{head}: MCU failsafe after " + ("-" if fs is None else f"{fs:.1f} ms")
    return head


def exit_code(s: dict[str, Any]) -> int:
    """0 for a run that ran (a fall is a result), 3 when an expectation of its scenario
    failed, 130 when Ctrl-C ended it, 128 + n for signal n."""
    code = stop_exit_code(s.get("stopped_by"))
    if code == 0 and expect.failed(s.get("expectations")):
        return EXPECTATION_FAILED
    return code
