"""``hil-bench reproduce``: the paper's experiment set as SIL runs, figures and a table.

Cases (paper figure numbers): no controller (Fig. 9), MPC with d = 0 (Fig. 10), MPC with
d = 2 (Fig. 11-12), MPC+TDC with d = 2 (Fig. 13-14), the +20 % mismatch scenario with and
without TDC, and this project's own: the delay-aware predictor (it assumes the true d = 2)
and the horizon MPC with the motors' limits (hmpc, hmpc+tdc; its predictor assumes d).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil_bench.api import check_steps
from hil_bench.config import apply_values, load_run
from hil_bench.records import write_json
from hil_bench.rundir import check_out_dir, write_text
from hil_bench.runner import stop
from hil_bench.runner.stop import StopSignals
from hil_bench.runner.stop import exit_code as stop_exit_code

PAPER_PITCH_CHANGE = -44.0  # % change of max displacement with TDC, paper section 3
PAPER_TORQUE_CHANGE = -7.0  # % change of max torque with TDC


@dataclass(frozen=True)
class Case:
    key: str
    label: str
    scenario: str
    controller: str
    delay: int
    predict_delay: int | None = None  # None: the mode's default (0 for mpc, d for hmpc)
    values: tuple[tuple[str, Any], ...] = ()  # controller.toml values set for this case


# Issue 22's estimator and lower layer (docs/controller.md): the cases above stay today's
NEW = (("estimator.kind", "kinematic"), ("lower.current", "observed"))
NEW_LABEL = ", kinematic estimator + current observer (ours)"


CASES = [
    Case("fig9", "Fig. 9: no controller", "paper-nodelay", "none", 0),
    Case("fig10", "Fig. 10: MPC, d = 0", "paper-nodelay", "mpc", 0),
    Case("fig11", "Fig. 11-12: MPC, d = 2", "paper-delay2", "mpc", 2),
    Case("fig13", "Fig. 13-14: MPC+TDC, d = 2", "paper-delay2", "mpc+tdc", 2),
    Case("mismatch-mpc", "mismatch +20 %: MPC, d = 2", "mismatch", "mpc", 2),
    Case("mismatch-tdc", "mismatch +20 %: MPC+TDC, d = 2", "mismatch", "mpc+tdc", 2),
    Case("aware-mpc", "delay-aware MPC, d = 2 (ours)", "paper-delay2", "mpc", 2, 2),
    Case("aware-tdc", "delay-aware MPC+TDC, d = 2 (ours)", "paper-delay2", "mpc+tdc", 2, 2),
    Case("hmpc-d0", "horizon MPC, d = 0 (ours)", "paper-nodelay", "hmpc", 0),
    Case("hmpc-d2", "horizon MPC, d = 2 (ours)", "paper-delay2", "hmpc", 2),
    Case("hmpc-tdc", "horizon MPC+TDC, d = 2 (ours)", "paper-delay2", "hmpc+tdc", 2),
    Case("mismatch-hmpc-tdc", "mismatch +20 %: horizon MPC+TDC, d = 2 (ours)", "mismatch",
         "hmpc+tdc", 2),
    Case("fig10-new", "MPC, d = 0" + NEW_LABEL, "paper-nodelay", "mpc", 0, values=NEW),
    Case("fig11-new", "MPC, d = 2" + NEW_LABEL, "paper-delay2", "mpc", 2, values=NEW),
    Case("fig13-new", "MPC+TDC, d = 2" + NEW_LABEL, "paper-delay2", "mpc+tdc", 2, values=NEW),
    Case("aware-mpc-new", "delay-aware MPC, d = 2" + NEW_LABEL, "paper-delay2", "mpc", 2, 2,
         values=NEW),
    Case("hmpc-d2-new", "horizon MPC, d = 2" + NEW_LABEL, "paper-delay2", "hmpc", 2,
         values=NEW),
    Case("hmpc-tdc-new", "horizon MPC+TDC, d = 2" + NEW_LABEL, "paper-delay2", "hmpc+tdc", 2,
         values=NEW),
    Case("mismatch-tdc-new", "mismatch +20 %: MPC+TDC, d = 2" + NEW_LABEL, "mismatch",
         "mpc+tdc", 2, values=NEW),
]

TDC_PAIRS = [("fig11", "fig13", "TDC at d = 2 (paper: Fig. 11 vs 13)"),
             ("mismatch-mpc", "mismatch-tdc", "TDC with +20 % mismatch, d = 2"),
             ("aware-mpc", "aware-tdc", "TDC with the delay-aware predictor, d = 2")]
HMPC_PAIRS = [("fig10", "hmpc-d0", "horizon MPC vs MPC, d = 0"),
              ("fig11", "hmpc-d2", "horizon MPC vs the paper's MPC, d = 2"),
              ("aware-mpc", "hmpc-d2", "horizon MPC vs the delay-aware MPC, d = 2"),
              ("fig13", "hmpc-tdc", "horizon MPC+TDC vs MPC+TDC, d = 2"),
              ("aware-tdc", "hmpc-tdc", "horizon MPC+TDC vs delay-aware MPC+TDC, d = 2"),
              ("mismatch-tdc", "mismatch-hmpc-tdc", "horizon MPC+TDC vs MPC+TDC, mismatch"),
              ("aware-mpc-new", "hmpc-d2-new",
               "horizon MPC vs the delay-aware MPC, d = 2, both on the new estimator")]
NEW_PAIRS = [(old, f"{old}-new", label) for old, label in
             (("fig10", "MPC, d = 0"), ("fig11", "MPC, d = 2"), ("fig13", "MPC+TDC, d = 2"),
              ("aware-mpc", "delay-aware MPC, d = 2"), ("hmpc-d2", "horizon MPC, d = 2"),
              ("hmpc-tdc", "horizon MPC+TDC, d = 2"), ("mismatch-tdc", "mismatch: MPC+TDC"))]


def register(sub: Any) -> None:
    p = sub.add_parser(
        "reproduce", help="the paper's experiments: figures and table", description=__doc__
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("runs/reproduce"),
        help="directory for figures, results.md and results.json",
    )
    p.add_argument("--duration", type=float, help="override each scenario's duration [s]")
    p.add_argument("--no-figures", action="store_true", help="table only (no Qt needed)")
    p.set_defaults(func=cmd_reproduce)


def run_cases(duration: float | None = None) -> dict[str, tuple[np.ndarray, dict[str, Any]]]:
    """Every case as a SIL run; a stop signal ends the case under way and the rest."""
    from hil_bench.api import run_config

    results = {}
    for i, c in enumerate(CASES, 1):
        if stop.requested():
            break
        # progress, and for a test the evidence that the cases before this one are done
        print(f"reproduce: case {i}/{len(CASES)} {c.key} ...", file=sys.stderr, flush=True)
        run = load_run(
            c.scenario,
            controller=c.controller,
            delay=c.delay,
            predict_delay=c.predict_delay,
            duration_s=duration,
        )
        if c.values:
            run = apply_values(run, dict(c.values), f"reproduce case {c.key}")
        res = run_config(run, target="sil")
        arr, summary = res.arrays, res.summary
        summary["case"] = c.key
        summary["label"] = c.label
        results[c.key] = (arr, summary)
        if summary["stopped_by"]:
            break
        pitch = arr["pitch"]
        # Oscillation about the mean lean: the part a controller can act on (the mean is
        # the lean-back that balances the rider's mean lean torque, see docs/results.md).
        summary["max_abs_pitch_dev_deg"] = float(np.degrees(np.max(np.abs(pitch - pitch.mean()))))
    return results


def _change(new: float, old: float) -> float:
    return 100.0 * (new - old) / old if old else float("nan")


def comparisons(res: dict[str, tuple[np.ndarray, dict[str, Any]]],
                pairs: list[tuple[str, str, str]] = TDC_PAIRS) -> list[dict[str, Any]]:
    """What the second case of each pair changes against the first (by default what TDC
    changes, beside the paper's figures)."""
    rows = []
    for base, other, what in pairs:
        a, b = res[base][1], res[other][1]
        rows.append({
            "what": what,
            "max_pitch_change_pct": _change(b["max_abs_pitch_deg"], a["max_abs_pitch_deg"]),
            "pitch_dev_change_pct": _change(b["max_abs_pitch_dev_deg"], a["max_abs_pitch_dev_deg"]),
            "max_torque_change_pct": _change(b["max_abs_torque_nm"], a["max_abs_torque_nm"]),
        })  # fmt: skip
    return rows


def table_markdown(res: dict[str, tuple[np.ndarray, dict[str, Any]]]) -> str:
    lines = [
        "| case | fell | max \\|pitch\\| [deg] | max \\|pitch - mean\\| [deg] | rms pitch [deg] "
        "| max \\|torque\\| [N m] | max \\|duty\\| |",
        "|---|---|---|---|---|---|---|",
    ]
    for _, s in res.values():
        fell = f"yes, {s['fall_time_s']:.2f} s" if s["fell"] else "no"
        lines.append(
            f"| {s['label']} | {fell} | {s['max_abs_pitch_deg']:.3f} | "
            f"{s['max_abs_pitch_dev_deg']:.3f} | {s['rms_pitch_deg']:.3f} | "
            f"{s['max_abs_torque_nm']:.1f} | {s['max_abs_duty']:.3f} |"
        )
    lines += [
        "",
        "| what TDC changes | max \\|pitch\\| | max \\|pitch - mean\\| | max \\|torque\\| |",
        "|---|---|---|---|",
        f"| paper (Fig. 11-14) | {PAPER_PITCH_CHANGE:+.0f} % | - | {PAPER_TORQUE_CHANGE:+.0f} % |",
    ]
    lines += _change_rows(comparisons(res))
    lines += ["", "| what the horizon MPC changes | max \\|pitch\\| | max \\|pitch - mean\\| "
              "| max \\|torque\\| |", "|---|---|---|---|"]
    lines += _change_rows(comparisons(res, HMPC_PAIRS))
    lines += ["", "| what the kinematic estimator + current observer change | max \\|pitch\\| "
              "| max \\|pitch - mean\\| | max \\|torque\\| |", "|---|---|---|---|"]
    lines += _change_rows(comparisons(res, NEW_PAIRS))
    return "\n".join(lines) + "\n"


def _change_rows(rows: list[dict[str, Any]]) -> list[str]:
    return [f"| {r['what']} | {r['max_pitch_change_pct']:+.1f} % | "
            f"{r['pitch_dev_change_pct']:+.1f} % | {r['max_torque_change_pct']:+.1f} % |"
            for r in rows]


def export_figures(res: dict[str, tuple[np.ndarray, dict[str, Any]]], out: Path) -> list[Path]:
    from hil_bench.plots import Series, export_panels

    def s(key: str, col: str, label: str, scale: float = 1.0) -> Series:
        arr = res[key][0]
        return Series(label, arr["t"], arr[col] * scale)

    deg = float(np.degrees(1.0))
    figs = [
        ("fig09-no-controller.png", "Fig. 9: no controller, eq. 32 lean",
         [("pitch [deg]", [s("fig9", "pitch", "pitch", deg)]),
          ("pitch rate [rad/s]", [s("fig9", "pitch_rate", "pitch rate")])]),
        ("fig10-mpc-nodelay.png", "Fig. 10: MPC, motors without delay (d = 0)",
         [("pitch [deg]", [s("fig10", "pitch", "pitch", deg)]),
          ("torque [N m]", [s("fig10", "motor_torque", "motor torque, both wheels")])]),
        ("fig11-mpc-delay2.png", "Fig. 11: MPC, motor delay d = 2",
         [("pitch [deg]", [s("fig11", "pitch", "pitch", deg)]),
          ("torque [N m]", [s("fig11", "motor_torque", "motor torque, both wheels")])]),
        ("fig12-torque-delay.png", "Fig. 12: MPC torque with and without motor delay",
         [("torque [N m]", [s("fig10", "motor_torque", "d = 0"),
                            s("fig11", "motor_torque", "d = 2")])]),
        ("fig13-mpc-tdc-delay2.png", "Fig. 13: MPC+TDC, motor delay d = 2",
         [("pitch [deg]", [s("fig11", "pitch", "MPC", deg), s("fig13", "pitch", "MPC+TDC", deg)]),
          ("h_hat [rad/s^2]", [s("fig13", "h_hat", "TDC estimate")])]),
        ("fig14-torque-tdc.png", "Fig. 14: torque with and without TDC (d = 2)",
         [("torque [N m]", [s("fig11", "motor_torque", "MPC"),
                            s("fig13", "motor_torque", "MPC+TDC")])]),
        ("mismatch.png", "Mismatch +20 % (mass, inertia, COG height), d = 2",
         [("pitch [deg]", [s("mismatch-mpc", "pitch", "MPC", deg),
                           s("mismatch-tdc", "pitch", "MPC+TDC", deg)]),
          ("torque [N m]", [s("mismatch-mpc", "motor_torque", "MPC"),
                            s("mismatch-tdc", "motor_torque", "MPC+TDC")])]),
        ("delay-aware.png", "Delay-aware predictor (assumes d = 2) vs the paper's MPC",
         [("pitch [deg]", [s("fig11", "pitch", "paper MPC", deg),
                           s("aware-mpc", "pitch", "delay-aware MPC", deg),
                           s("aware-tdc", "pitch", "delay-aware MPC+TDC", deg)])]),
        ("hmpc.png", "Horizon MPC with the motors' limits vs the one-step MPC, d = 2",
         [("pitch [deg]", [s("fig11", "pitch", "paper MPC", deg),
                           s("hmpc-d2", "pitch", "horizon MPC", deg),
                           s("hmpc-tdc", "pitch", "horizon MPC+TDC", deg)]),
          ("torque [N m]", [s("fig11", "motor_torque", "paper MPC"),
                            s("hmpc-d2", "motor_torque", "horizon MPC"),
                            s("hmpc-tdc", "motor_torque", "horizon MPC+TDC")])]),
    ]  # fmt: skip
    return [export_panels(out / name, title, panels) for name, title, panels in figs]


def cmd_reproduce(args: argparse.Namespace) -> int:
    if args.duration is not None:
        check_steps(load_run(CASES[0].scenario, duration_s=args.duration))
    check_out_dir(args.out, "--out")
    with StopSignals():
        res = run_cases(args.duration)
    stopped = stop.requested() or next((s["stopped_by"] for _, s in res.values()
                                         if s["stopped_by"]), None)
    if stopped:  # not every case ran: the table needs them all
        write_json(args.out / "results.json", {"cases": [s for _, s in res.values()],
                                               "stopped_by": stopped})
        print(f"stopped by {stopped} after {len(res)} of {len(CASES)} cases; "
              f"written: {args.out}/results.json")
        return stop_exit_code(stopped)
    table = table_markdown(res)
    write_text(args.out / "results.md", table)
    write_json(args.out / "results.json", {
        "cases": [s for _, s in res.values()],
        "tdc_changes": comparisons(res),
        "hmpc_changes": comparisons(res, HMPC_PAIRS),
        "new_estimator_changes": comparisons(res, NEW_PAIRS),
        "paper": {"max_pitch_change_pct": PAPER_PITCH_CHANGE,
                  "max_torque_change_pct": PAPER_TORQUE_CHANGE},
    })  # fmt: skip
    print(table)
    if not args.no_figures:
        for p in export_figures(res, args.out):
            print(f"figure: {p}")
    print(f"results: {args.out}/results.md, {args.out}/results.json")
    return 0
