"""``hil-bench run``: a hardware-in-the-loop run against the virtual MCU or a board, and
``hil-bench replay``: open a run's recording in the rerun viewer."""

from __future__ import annotations

import argparse
import datetime as dt
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from hil_bench.commands.sim import add_run_options, print_summary
from hil_bench.config import load_run
from hil_bench.errors import UserError
from hil_bench.records import write_json

RUNS_DIR = Path("runs")


def register(sub: Any) -> None:
    p = sub.add_parser("run", help="hardware-in-the-loop run (virtual MCU or a board)",
                       description=__doc__)
    target = p.add_mutually_exclusive_group()
    target.add_argument("--vmcu", action="store_true",
                        help="the firmware in the virtual MCU (simavr); the default")
    target.add_argument("--port", help="serial port of a board running the firmware")
    p.add_argument("--baud", type=int, default=500_000, help="link speed (default 500000)")
    p.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--rate", type=float, default=None, help="sample rate [Hz] (config: 100)")
    p.add_argument("--faults", default=None,
                   help="inject link faults, e.g. drop=0.01,corrupt=0.001,seed=1 "
                        "(docs/protocol.md)")
    live = p.add_mutually_exclusive_group()
    live.add_argument("--viewer", action="store_true", help="stream to the rerun viewer")
    live.add_argument("--serve", action="store_true",
                      help="serve rerun's web viewer on 127.0.0.1 and stream to it")
    p.add_argument("--dashboard", action="store_true",
                   help="live pyqtgraph dashboard (a process of its own, reading the arrays)")
    p.add_argument("--quiet", action="store_true", help="no status line while running")
    add_run_options(p)
    p.set_defaults(func=cmd_run)

    r = sub.add_parser("replay", help="open a run's recording in the rerun viewer")
    r.add_argument("run_dir", type=Path)
    r.set_defaults(func=cmd_replay)

    d = sub.add_parser("dashboard", help="pyqtgraph dashboard of a run (live or finished)")
    d.add_argument("run_dir", type=Path)
    d.add_argument("--png", type=Path, help="render once to this PNG and exit (headless)")
    d.set_defaults(func=cmd_dashboard)


def default_run_dir(name: str, target: str) -> Path:
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return RUNS_DIR / f"{stamp}-{name}-{target}"


def cmd_run(args: argparse.Namespace) -> int:
    from hil_bench.bench.hil import HilOptions, check_rate, run_hil, run_on_vmcu
    from hil_bench.link import FaultConfig, open_transport

    run = load_run(args.scenario, controller=args.controller, delay=args.delay,
                   duration_s=args.duration, seed=args.seed, predict_delay=args.predict_delay)
    faults = None
    if args.faults:
        try:
            faults = FaultConfig.parse(args.faults)
        except ValueError as e:
            raise UserError(str(e)) from None  # "faults: drop=...: ..." names the option
    if args.baud <= 0:
        raise UserError(f"--baud {args.baud}: must be a positive number of bits per second")
    if args.rate is not None and not args.rate > 0:
        raise UserError(f"--rate {args.rate:g}: must be a positive rate in Hz")
    rate_hz = args.rate if args.rate is not None else run.vehicle.sampling.rate_hz
    check_rate(run, rate_hz)
    target = "serial" if args.port else "vmcu"
    out = args.out or default_run_dir(run.name, target)
    if args.port and not os.path.exists(args.port) and "://" not in args.port:
        raise UserError(f"serial port {args.port} does not exist")
    viewer = None
    if args.viewer or args.serve:
        from hil_bench.viz.rerun_log import LiveViewer

        viewer = LiveViewer("serve" if args.serve else "spawn")
        if viewer.web_url:
            print(f"rerun web viewer: {viewer.web_url}")
    dashboard = None
    if args.dashboard:
        dashboard = subprocess.Popen([sys.executable, "-m", "hil_bench.viz.dashboard", str(out)])
    opts = HilOptions(port=args.port or "", target=target, mode=args.mode, baud=args.baud,
                      rate_hz=rate_hz, faults=faults,
                      status_line=not args.quiet, live_url=viewer.url if viewer else None)
    try:
        if target == "serial":
            summary = run_hil(run, opts, out, open_port=open_transport)
        else:
            summary = run_on_vmcu(run, opts, out)
    finally:
        if viewer is not None:
            viewer.close()
        if dashboard is not None:
            print("dashboard: still open; close its window when done")
    print_summary(summary)
    print(f"timing: {summary['deadline_misses']} deadline misses, RTT p50 "
          f"{_ms(summary['rtt_ms']['p50'])} p99 {_ms(summary['rtt_ms']['p99'])} "
          f"(floor {summary['rtt_limit_ms']:.2f} ms), lateness p99 "
          f"{_us(summary['lateness_us']['p99'])}, control step "
          f"{summary['fw_cycles']['p50']:,.0f} cycles")
    if summary.get("stopped_by"):
        print(f"stopped by {summary['stopped_by']} after {summary['steps']} steps")
    print(f"recording: {out}  (open it with: hil-bench replay {out})")
    if args.json:
        write_json(args.json, summary)
    return 130 if summary.get("stopped_by") else 0


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f} ms"


def _us(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f} us"


def cmd_replay(args: argparse.Namespace) -> int:
    from hil_bench.viz.rerun_log import LiveViewer

    rrd = args.run_dir / "recording.rrd" if args.run_dir.is_dir() else args.run_dir
    if not rrd.exists():
        raise UserError(f"{rrd}: no rerun recording there")
    exe = LiveViewer.executable()
    return subprocess.call([exe, str(rrd)])


def cmd_dashboard(args: argparse.Namespace) -> int:
    from hil_bench.viz.dashboard import main as dashboard_main

    if not (args.run_dir / "arrays.npy").exists():
        raise UserError(f"{args.run_dir}: no arrays.npy there (not a run directory)")
    argv = [str(args.run_dir)] + (["--png", str(args.png)] if args.png else [])
    return dashboard_main(argv)
