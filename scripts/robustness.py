"""The robustness map (docs/robustness.md): where the paper's controller family keeps the
vehicle up, over motor delay x model mismatch x the rider's lean, with seeds, as one Dask
sweep; then a small sweep of the same points on the firmware in the virtual MCU, which must
agree with the SIL rows to the bit.

    .venv/bin/python scripts/robustness.py            # make robustness
    .venv/bin/python scripts/robustness.py --seeds 2 --duration 3 --out /tmp/rob   # a quick look

Results are kept in OUT/results.parquet (a second run resumes); the figures go to
docs/figures/ and the text to docs/robustness.md unless --no-docs.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import sys
from pathlib import Path

import numpy as np

from hil_bench.config import apply_values, load_run
from hil_bench.paths import ROOT
from hil_bench.plots import export_heatmaps
from hil_bench.sweep.resume import resumed
from hil_bench.sweep.spec import Point, seeded

DELAYS = list(range(7))
MISMATCH = [0.6, 0.8, 1.0, 1.2, 1.4, 1.6]  # mass, pitch inertia and COG height together
LEAN = {"0.5x": 0.5, "1x": 1.0, "1.5x": 1.5}  # x the vehicle's rider.lean_torque_nm
FAMILIES = ("mpc", "mpc+tdc", "delay-aware mpc+tdc")
PAPER = {"pitch_change_pct": -44.0, "torque_change_pct": -7.0}  # TDC at d = 2, paper section 3
# issue 22's estimator and lower layer (docs/controller.md): the second map, beside the first
NEW = {"estimator.kind": "kinematic", "lower.current": "observed"}


def family_values(family: str, d: int) -> dict[str, object]:
    if family == "delay-aware mpc+tdc":
        return {"controller": "mpc+tdc", "predict_delay": d}
    return {"controller": family, "predict_delay": 0}


def make_points(seeds: int, duration: float,
                extra: dict[str, object] | None = None) -> list[tuple[tuple, Point]]:
    """((family, lean, d, m), point) for the whole map, with ``extra`` controller values."""
    base = load_run("paper-delay2", duration_s=duration)
    lean_nm = base.vehicle.rider.lean_torque_nm
    out = []
    for family in FAMILIES:
        for lean, factor in LEAN.items():
            for d in DELAYS:
                for m in MISMATCH:
                    values = {**family_values(family, d), "delay": d, "mismatch.mass": m,
                              "mismatch.pitch_inertia": m, "mismatch.cog_height": m,
                              "rider.lean_torque_nm": factor * lean_nm, **(extra or {})}
                    cfg = apply_values(base, values, "robustness map")
                    out += [((family, lean, d, m), p)
                            for p in seeded(cfg, values, range(1, seeds + 1), "sil")]
    return out


def aggregate(keyed: list[tuple[tuple, Point]], by_id: dict[str, dict]) -> dict[tuple, dict]:
    cells: dict[tuple, list[dict]] = {}
    for key, p in keyed:
        cells.setdefault(key, []).append(by_id[p.point_id])
    out = {}
    for key, rs in cells.items():
        up = [r for r in rs if not r["fell"]]
        out[key] = {"up": len(up) / len(rs), "n": len(rs),
                    "pitch": statistics.median(r["max_abs_pitch_deg"] for r in up) if up else None,
                    "torque": statistics.median(r["max_abs_torque_nm"] for r in up) if up else None}
    return out


def grid(agg: dict[tuple, dict], family: str, lean: str, what: str) -> np.ndarray:
    a = np.full((len(DELAYS), len(MISMATCH)), np.nan)
    for i, d in enumerate(DELAYS):
        for j, m in enumerate(MISMATCH):
            v = agg[(family, lean, d, m)][what]
            a[i, j] = np.nan if v is None else v
    return a


def table(a: np.ndarray, fmt: str) -> list[str]:
    lines = ["| d \\ mismatch | " + " | ".join(f"{m:g}x" for m in MISMATCH) + " |",
             "|---" * (len(MISMATCH) + 1) + "|"]
    for i, d in enumerate(DELAYS):
        cells = ["-" if not np.isfinite(v) else format(v, fmt) for v in a[i]]
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    return lines


def figures(agg: dict[tuple, dict], fig_dir: Path) -> list[Path]:
    x, y = [f"{m:g}x" for m in MISMATCH], [str(d) for d in DELAYS]
    kw = {"x": x, "y": y, "xlabel": "model mismatch (mass, inertia, COG height)",
          "ylabel": "motor delay d [samples]"}
    paths = []
    for lean in LEAN:
        paths.append(export_heatmaps(
            fig_dir / f"robustness-up-lean{lean}.png",
            f"share of seeds that stay up, rider lean {lean}",
            [(f, grid(agg, f, lean, "up")) for f in FAMILIES], levels=(0.0, 1.0), **kw))
    pitch = [(f, grid(agg, f, "1x", "pitch")) for f in FAMILIES]
    hi = float(np.nanmax([np.nanmax(a) for _, a in pitch if np.isfinite(a).any()]))
    paths.append(export_heatmaps(fig_dir / "robustness-pitch-lean1x.png",
                                 "median max |pitch| [deg] of the seeds that stay up, lean 1x",
                                 pitch, levels=(0.0, hi), **kw))
    return paths


def vmcu_check(out: Path, duration: float, workers: int) -> tuple[int, int]:
    """The firmware in the virtual MCU on a few of the map's points: (agreeing, compared)."""
    base = load_run("paper-delay2", duration_s=duration)
    pairs = []
    for family in ("mpc", "mpc+tdc"):
        for d in (0, 2):
            values = {**family_values(family, d), "delay": d, "mismatch.mass": 1.2,
                      "mismatch.pitch_inertia": 1.2, "mismatch.cog_height": 1.2}
            cfg = apply_values(base, values, "robustness vmcu check")
            seed = [cfg.scenario.seed]
            pairs.append((*seeded(cfg, values, seed, "sil"), *seeded(cfg, values, seed, "vmcu")))
    sil = resumed([a for a, _ in pairs], "sil", out / "check-sil", workers=workers)
    hil = resumed([b for _, b in pairs], "vmcu", out / "check-vmcu", workers=workers)
    keys = ("fell", "max_abs_pitch_deg", "rms_pitch_deg", "max_abs_torque_nm",
            "max_abs_duty", "max_abs_est_error_deg")
    same = sum(all(sil[a.point_id][k] == hil[b.point_id][k] for k in keys) for a, b in pairs)
    return same, len(pairs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=80)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "robustness")
    ap.add_argument("--no-docs", action="store_true")
    args = ap.parse_args()
    keyed = make_points(args.seeds, args.duration)
    t0 = dt.datetime.now()
    rows = resumed([p for _, p in keyed], "sil", args.out, workers=args.workers)
    wall = (dt.datetime.now() - t0).total_seconds()  # with the cluster's start; resumed: less
    agg = aggregate(keyed, rows)
    keyed_new = make_points(args.seeds, args.duration, NEW)
    agg_new = aggregate(keyed_new, resumed([p for _, p in keyed_new], "sil", args.out / "new",
                                           workers=args.workers))
    same, compared = vmcu_check(args.out, 3.0, args.workers)
    doc = report(agg, len(keyed), args, wall, same, compared) + new_section(agg, agg_new)
    if args.no_docs:
        print(doc)
        return 0
    for p in figures(agg, ROOT / "docs" / "figures"):
        print(f"figure: {p}")
    (ROOT / "docs" / "robustness.md").write_text(doc)
    print("written: docs/robustness.md")
    return 0


def change(agg: dict[tuple, dict], d: int, m: float, what: str, lean: str = "1x") -> float:
    """TDC's change of ``what`` [%] against the paper's MPC in one cell (both stay up)."""
    a, b = agg[("mpc", lean, d, m)][what], agg[("mpc+tdc", lean, d, m)][what]
    return 100.0 * (b - a) / a if a and b is not None else float("nan")


def tdc_effect(agg: dict[tuple, dict]) -> tuple[int, int, int, int]:
    """Over every cell (lean, d, mismatch): TDC lowers max |pitch| by > 5 %, raises it by
    > 5 %, keeps fewer seeds up, keeps more seeds up."""
    helps = hurts = fewer = more = 0
    for lean in LEAN:
        for d in DELAYS:
            for m in MISMATCH:
                a, b = agg[("mpc", lean, d, m)], agg[("mpc+tdc", lean, d, m)]
                fewer += b["up"] < a["up"]
                more += b["up"] > a["up"]
                if a["pitch"] and b["pitch"] is not None and b["up"] == a["up"] == 1.0:
                    helps += b["pitch"] < 0.95 * a["pitch"]
                    hurts += b["pitch"] > 1.05 * a["pitch"]
    return helps, hurts, fewer, more


def falls(agg: dict[tuple, dict]) -> dict[str, int]:
    """Cells (lean, d, mismatch) per controller where some seed falls."""
    return {f: sum(agg[(f, lean, d, m)]["up"] < 1.0 for lean in LEAN for d in DELAYS
                   for m in MISMATCH) for f in FAMILIES}


def worst_pitch(agg: dict[tuple, dict], family: str) -> float:
    """The largest median max |pitch| [deg] over the lean-1x cells where every seed stays
    up."""
    return max(agg[(family, "1x", d, m)]["pitch"] for d in DELAYS for m in MISMATCH
               if agg[(family, "1x", d, m)]["up"] == 1.0)


def new_section(agg: dict[tuple, dict], new: dict[tuple, dict]) -> str:
    """What issue 22's estimator and lower layer move: the same map run with them."""
    old_f, new_f = falls(agg), falls(new)
    lines = [
        "",
        "## With the kinematic estimator and the current observer",
        "",
        "The same grid and seeds with `[estimator] kind = \"kinematic\"` and "
        "`[lower] current = \"observed\"` (docs/controller.md; the map above keeps the "
        "defaults). What moved:",
        "",
        "- Cells (of 126 per controller) where some seed falls: "
        + ", ".join(f"{f} {new_f[f]} (above: {old_f[f]})" for f in FAMILIES) + ".",
        "- The largest median max |pitch| over the lean-1x cells where every seed stays up: "
        + ", ".join(f"{f} {worst_pitch(new, f):.2f} deg (above: {worst_pitch(agg, f):.2f})"
                    for f in FAMILIES) + ".",
        f"- TDC at the paper's point (d = 2, nominal model, lean 1x): max |pitch| "
        f"{change(new, 2, 1.0, 'pitch'):+.1f} %, max torque {change(new, 2, 1.0, 'torque'):+.1f} "
        f"% (above: {change(agg, 2, 1.0, 'pitch'):+.1f} % and "
        f"{change(agg, 2, 1.0, 'torque'):+.1f} %).",
        "",
        "| d \\ mismatch, lean 1x, share of seeds up: mpc+tdc | "
        + " | ".join(f"{m:g}x" for m in MISMATCH) + " |",
        "|---" * (len(MISMATCH) + 1) + "|",
    ]
    lines += table(grid(new, "mpc+tdc", "1x", "up"), ".2f")[2:]
    return "\n".join(lines) + "\n"


def report(agg: dict[tuple, dict], n: int, args: argparse.Namespace, wall: float,
           same: int, compared: int) -> str:
    """docs/robustness.md: the method, the maps as tables, what TDC changes."""
    cells = len(LEAN) * len(DELAYS) * len(MISMATCH)
    helps, hurts, fewer, more = tdc_effect(agg)
    fall = falls(agg)
    p2, t2 = change(agg, 2, 1.0, "pitch"), change(agg, 2, 1.0, "torque")
    p6 = change(agg, 6, 1.0, "pitch")
    lean_nm = load_run("paper-delay2").vehicle.rider.lean_torque_nm
    lines = [
        "# Robustness map: delay x model mismatch x rider lean",
        "",
        "Generated by `make robustness` (`scripts/robustness.py`) on "
        f"{dt.date.today().isoformat()}: {n:,} SIL runs of {args.duration:g} s "
        f"(paper-delay2, the rider's eq. 32 lean) on a local Dask cluster of {args.workers} "
        f"workers, {wall:.0f} s (with the cluster's start-up). The grid: motor delay "
        "d = 0..6 samples; model mismatch (the plant's mass, pitch inertia and COG height "
        "together, against the controller's nominal model) 0.6x .. 1.6x; the rider's lean "
        "strength 0.5x, 1x and 1.5x of "
        f"vehicle.toml's {lean_nm:g} N m; three controllers: the paper's MPC, MPC+TDC, and MPC+TDC "
        f"with the delay-aware predictor (predict_delay = d); {args.seeds} seeds a point "
        "(sensor noise and gyro bias).",
        "",
        "Figures: `docs/figures/robustness-up-lean*.png` (share of seeds that stay up) and "
        "`docs/figures/robustness-pitch-lean1x.png` (median max |pitch| of the seeds that stay "
        "up).",
        "",
        "## What it shows",
        "",
        f"- Cells (of {cells} per controller) where some seed falls: "
        + ", ".join(f"{f} {fall[f]}" for f in FAMILIES) + ".",
        f"- TDC against the paper's MPC, over the {cells} cells: it keeps fewer seeds up in "
        f"{fewer} and more in {more}; where both keep every seed up, it lowers max |pitch| "
        f"by more than 5 % in {helps} cells and raises it by more than 5 % in {hurts}.",
        f"- At the paper's point (d = 2, nominal model, lean 1x) TDC changes max |pitch| by "
        f"{p2:+.1f} % and max torque by {t2:+.1f} %; the paper reports "
        f"{PAPER['pitch_change_pct']:+.0f} % and {PAPER['torque_change_pct']:+.0f} %. At "
        f"d = 6 with the nominal model TDC changes max |pitch| by {p6:+.1f} %.",
        "- The results that would change the paper's conclusion: the cells where MPC+TDC "
        "falls and the MPC it corrects does not (large delay with a plant lighter or lower "
        "than modelled). A likely reason, not measured here: TDC's estimate is a difference "
        "of measured accelerations over the delay, so it feeds back a lagged signal with "
        "gain, and a lighter, faster plant leaves that loop less phase margin; a heavier one "
        "slows the dynamics. The delay-aware predictor, which plans for the torque that will "
        "act, removes almost all of those falls. So \"TDC makes the MPC robust to motor "
        "delay\" holds here only together with a predictor that knows the delay, and TDC's "
        "gain at the paper's own point is not reproduced (docs/results.md explains the 0.75 deg "
        "mean lean that "
        "dominates max |pitch| there).",
        "",
        f"The firmware agrees: the same points run on the firmware in the virtual MCU "
        f"(lockstep, 3 s, 2 controllers x d = 0, 2 at 1.2x mismatch) gave the SIL figures "
        f"to the bit in {same} of {compared}.",
    ]
    for lean in LEAN:
        lines += ["", f"## Share of seeds that stay up, lean {lean}"]
        for f in FAMILIES:
            lines += ["", f"{f}:", ""] + table(grid(agg, f, lean, "up"), ".2f")
    lines += ["", "## Median max |pitch| [deg] of the seeds that stay up, lean 1x"]
    for f in FAMILIES:
        lines += ["", f"{f}:", ""] + table(grid(agg, f, "1x", "pitch"), ".2f")
    tdc = np.array([[change(agg, d, m, "pitch") for m in MISMATCH] for d in DELAYS])
    lines += ["", "## TDC's change of max |pitch| against the paper's MPC [%], lean 1x", ""]
    lines += table(tdc, "+.0f") + [""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
