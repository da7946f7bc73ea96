"""``hil-bench run``: a hardware-in-the-loop run against the virtual MCU or a board, and
``hil-bench replay``: open a run's recording in the rerun viewer."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path
from typing import Any

from hil_bench.commands.common import (
    add_run_options,
    check_outputs,
    exit_code,
    load,
    print_summary,
    replay_command,
)
from hil_bench.errors import RunError, UserError
from hil_bench.link.protocol import DEFAULT_BAUD, ErrorCode
from hil_bench.records import write_json
from hil_bench.rundir import Claimed, check_out_file, claim_run_dir, default_run_dir
from hil_bench.runner.pacing import PACINGS
from hil_bench.viz.rerun_log import LiveViewer, check_viewer  # rerun: imported when used


def register(sub: Any) -> None:
    p = sub.add_parser("run", help="hardware-in-the-loop run (virtual MCU or a board)",
                       description=__doc__)
    target = p.add_mutually_exclusive_group()
    target.add_argument("--vmcu", action="store_true",
                        help="the firmware in the virtual MCU (simavr); the default")
    target.add_argument("--port", help="serial port of a board running the firmware")
    p.add_argument("--elf", type=Path,
                   help="run this firmware ELF (anyone's, speaking docs/protocol.md) in the "
                        "virtual MCU instead of ours: checked for the protocol only")
    p.add_argument("--foreign", action="store_true",
                   help="with --port: the board runs its own firmware, not ours built from "
                        "config/ (its HELLO is checked for the protocol only)")
    p.add_argument("--baud", type=int, default=DEFAULT_BAUD,
                   help=f"link speed (default {DEFAULT_BAUD})")
    p.add_argument("--mode", dest="pacing", choices=PACINGS, default="realtime",
                   help="the pacing: realtime (the default) or lockstep")
    p.add_argument("--faults", default=None,
                   help="inject link faults, e.g. drop=0.01,corrupt=0.001,seed=1 "
                        "(docs/protocol.md)")
    live = p.add_mutually_exclusive_group()
    live.add_argument("--viewer", action="store_true", help="stream to the rerun viewer")
    live.add_argument("--serve", action="store_true",
                      help="serve rerun's web viewer on 127.0.0.1 and stream to it")
    live.add_argument("--connect", nargs="?", const=LiveViewer.URL, metavar="URL",
                      help="stream into a rerun viewer already running (default "
                           f"{LiveViewer.URL}); --viewer and --serve refuse its ports")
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


def cmd_run(args: argparse.Namespace) -> int:
    from hil_bench.api import check_steps, run_config
    from hil_bench.runner.targets import check_target

    cfg = load(args)
    target = args.port or "vmcu"
    t = check_target(target, args.pacing, args.baud, args.faults or cfg.faults, args.elf,
                     args.foreign)  # before any work
    check_steps(cfg)
    check_outputs(args)
    viewer = _viewer(args)  # before the run directory: a busy port leaves nothing behind
    dashboard = None
    try:
        out = (claim_run_dir(args.out, args.force) if args.out
               else default_run_dir(cfg.name, t.kind))
    except BaseException:
        if viewer is not None:
            viewer.stop()  # no run: no window left open for it
        raise
    if viewer is not None and viewer.web_url:
        print(f"rerun web viewer: {viewer.web_url}")
    try:
        if args.dashboard:
            dashboard = subprocess.Popen([sys.executable, "-m", "hil_bench.viz.dashboard",
                                          str(out)])
        res = run_config(cfg, target=target, pacing=t.pacing, baud=t.baud, faults=t.faults,
                         out=Claimed(out), live_url=viewer.url if viewer else args.connect,
                         status_line=not args.quiet, elf=t.firmware.elf,
                         foreign=args.foreign)
    finally:
        if viewer is not None:
            viewer.close()
        if dashboard is not None:
            code = dashboard.poll()
            print("dashboard: still open; close its window when done" if code is None
                  else f"dashboard: exited with status {code}")
    s = res.summary
    print_summary(s)
    print(f"timing: {s['deadline_misses']} deadline misses, RTT p50 "
          f"{_ms(s['rtt_ms']['p50'])} p99 {_ms(s['rtt_ms']['p99'])} "
          f"(floor {s['rtt_limit_ms']:.2f} ms), lateness p99 "
          f"{_us(s['lateness_us']['p99'])}, control step "
          f"{s['fw_cycles']['p50']:,.0f} cycles")
    _mcu_error(s)
    print(f"recording: {out}  (open it with: {replay_command(out)})")
    if args.json:
        write_json(args.json, s)
    return exit_code(s)


def _viewer(args: argparse.Namespace) -> Any:
    """The rerun viewer --viewer or --serve starts (a LiveViewer), or None; the one
    --connect names must listen now."""
    if args.connect is not None:
        check_viewer(args.connect)
    if not (args.viewer or args.serve):
        return None
    return LiveViewer("serve" if args.serve else "spawn")


# What the MCU's last STATUS error means (docs/protocol.md); 3 (SENSOR timeout) is the
# failsafe, which the run's own figures report.
_MCU_ERRORS = {ErrorCode.RX_OVERRUN: "its UART receive buffer overran",
               ErrorCode.STEP_OVERRUN: "its control step overran the sample period",
               ErrorCode.WATCHDOG: "it was reset by its watchdog",
               ErrorCode.PARAMS: "its parameter check failed"}


def _mcu_error(s: dict[str, Any]) -> None:
    code = (s.get("mcu_status") or {}).get("error")
    if code in _MCU_ERRORS:
        print(f"MCU: {_MCU_ERRORS[ErrorCode(code)]} (STATUS error {code})")


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f} ms"


def _us(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f} us"


def cmd_replay(args: argparse.Namespace) -> int:
    rrd = args.run_dir / "recording.rrd" if args.run_dir.is_dir() else args.run_dir
    if not rrd.exists():
        raise UserError(f"{rrd}: no rerun recording there")
    exe = LiveViewer.executable()
    return subprocess.call([exe, str(rrd)])


def cmd_dashboard(args: argparse.Namespace) -> int:
    from hil_bench.viz.dashboard import main as dashboard_main

    if not (args.run_dir / "arrays.npy").exists():
        raise UserError(f"{args.run_dir}: no arrays.npy there (not a run directory)")
    if args.png is not None:
        check_out_file(args.png, "--png")
    argv = [str(args.run_dir)] + (["--png", str(args.png)] if args.png else [])
    code = dashboard_main(argv)
    if args.png is not None and not (args.png.is_file() and args.png.stat().st_size > 0):
        raise RunError(f"--png {args.png}: the dashboard wrote nothing there")
    return code
