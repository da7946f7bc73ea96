"""``hil-bench bench``: run the project's benchmarks; write bench.json and bench.md (a
Markdown table of each figure beside its target, with the machine and the date)."""

from __future__ import annotations

import argparse
import datetime as dt
import math
import os
import platform
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hil_bench.boards import FLASH_MAX, RAM_MAX
from hil_bench.records import DTYPE, write_json
from hil_bench.runner.stages import STAGES

PARTS = ("sil", "link", "firmware", "realtime", "rates", "lanes", "sweep", "soak")
# soak takes half an hour: only when asked for
DEFAULT_PARTS = ("sil", "link", "firmware", "realtime", "rates", "lanes", "sweep")


def register(sub: Any) -> None:
    p = sub.add_parser("bench", help="run the benchmarks: JSON and a Markdown table",
                       description=__doc__)
    p.add_argument("--out", type=Path, default=Path("runs/bench"))
    p.add_argument("--soak-minutes", type=float, default=30.0)
    p.add_argument("--rate-seconds", type=float,
                   help="the rate sweep's run length at each rate and firmware (default 60; "
                        "2 with --quick)")
    p.add_argument("--only", default=",".join(DEFAULT_PARTS),
                   help=f"comma-separated subset of {','.join(PARTS)}")
    p.add_argument("--quick", action="store_true", help="shorter runs (a smoke test)")
    p.set_defaults(func=cmd_bench)


def machine() -> dict[str, Any]:
    return {"date": dt.date.today().isoformat(), "python": platform.python_version(),
            "platform": platform.platform(), "cpus": os.cpu_count()}


def _f(v: float | None, fmt: str = ",.0f") -> str:
    return "-" if v is None else format(v, fmt)


def table(r: dict[str, Any]) -> str:
    m = r["machine"]
    rows: list[tuple[str, str, str]] = []
    if "sil" in r:
        s = r["sil"]
        rows += [("SIL steps/s (plant + C core + recording)", _f(s["sil_steps_per_s"]),
                  ">= 10,000"),
                 ("the same through the sample-by-sample loop (sim before lanes)",
                  _f(s["sample_by_sample_steps_per_s"]), ""),
                 ("plant steps/s alone", _f(s["plant_steps_per_s"]), ""),
                 ("C core steps/s alone (ctypes)", _f(s["core_steps_per_s"]), "")]
    if "link" in r:
        k = r["link"]
        rows += [(f"Python {n} {w} frames/s", _f(k[f"{n}_{w}_per_s"]), ">= 50,000")
                 for n in ("sensor", "actuate") for w in ("encode", "decode")]
        rows += [(f"SENSOR + ACTUATE wire time at {int(b):,} baud", f"{v['round']:.3f} ms", "")
                 for b, v in k["wire_ms"].items()]
    if "firmware" in r:
        f = r["firmware"]
        rows += [("control step, median / max [cycles]",
                  f"{_f(f['cycles_p50'])} / {_f(f['cycles_max'])}", "<= 48,000"),
                 ("control step with predict_delay 2, median / max [cycles]",
                  f"{_f(f['2']['cycles_p50'])} / {_f(f['2']['cycles_max'])}", ""),
                 ("control step of hmpc+tdc (push), median / max [cycles]",
                  f"{_f(f['hmpc+tdc']['cycles_p50'])} / {_f(f['hmpc+tdc']['cycles_max'])}",
                  "<= 96,000"),
                 ("flash [bytes]", _f(f["flash_bytes"]), f"<= {FLASH_MAX:,}"),
                 ("static RAM [bytes]", _f(f["static_ram_bytes"]), f"<= {RAM_MAX:,}"),
                 ("stack high-water mark [bytes]", _f(f["stack_high_water_bytes"]), ""),
                 ("virtual MCU lockstep, 100 Hz loop [x real time]",
                  _f(f["lockstep_x_realtime"], ".1f"), ">= 5")]
    if "realtime" in r:
        t = r["realtime"]
        a = t["at_100hz"]
        secs = f"{a['steps'] / 100:g} s"
        rows += [(f"real time 100 Hz, {secs}: deadline misses",
                  f"{a['deadline_misses']} of {a['steps']:,}", "0"),
                 ("real time 100 Hz: RTT p50 / p99 [ms]",
                  f"{_f(a['rtt_ms']['p50'], '.2f')} / {_f(a['rtt_ms']['p99'], '.2f')}",
                  f"p50 <= {1.25 * a['rtt_limit_ms']:.2f} (1.25 x floor {a['rtt_limit_ms']:.2f})"),
                 ("real time 100 Hz: lateness p50 / p99 / max [us]",
                  f"{_f(a['lateness_us']['p50'])} / {_f(a['lateness_us']['p99'])} / "
                  f"{_f(a['lateness_us']['max'])}", "p99 <= 200"),
                 ("real time 100 Hz: share of the loop's time spent recording (arrays + rerun)",
                  _f(100 * a["logging_share"], ".2f") + " %", "")]
    if "rates" in r:
        rows += rate_rows(r["rates"])
    if "lanes" in r:
        n = r["lanes"]
        st = ", ".join(f"{k} {v:.3f}" for k, v in n["stage_us_per_step"].items())
        rows += [(f"one core: SIL steps/s in lanes ({n['points']} points of "
                  f"{n['steps_per_point']} steps at once)", _f(n["lanes_steps_per_s"]),
                  ">= 500,000"),
                 ("one core: SIL steps/s point by point (the engine before lanes)",
                  _f(n["per_point_steps_per_s"]), ""),
                 ("lanes / point by point, side by side", f"{n['ratio']:.1f}x", ">= 14x"),
                 ("lanes: us per lane step by stage", st, "")]
    if "sweep" in r:
        w = r["sweep"]
        rows += [(f"sweep, 1 worker: points/s / plant steps/s ({w['points']} points of "
                  f"{w['steps_per_point']} steps)",
                  f"{w['one_worker']['points_per_s']:.1f} / "
                  f"{_f(w['one_worker']['steps_per_s'])}", ""),
                 ("sweep, 2 workers: points/s / plant steps/s",
                  f"{w['two_workers']['points_per_s']:.1f} / "
                  f"{_f(w['two_workers']['steps_per_s'])}", ">= 1,000,000 steps/s"),
                 ("sweep scaling, 2 workers / 1 worker", f"{w['scaling']:.2f}x", ">= 1.8x")]
    if "soak" in r:
        k = r["soak"]
        rows += [(f"soak {k['minutes']:g} min real time: deadline misses",
                  f"{k['deadline_misses']} of {k['steps']:,}", "0"),
                 ("soak: lateness p99.9 [us]", _f(k["lateness_us_p999"]), ""),
                 ("soak: bench heap (anonymous memory) growth after the first minute [MB]",
                  _f(k["anon_growth_mb"], ".1f"), "a few MB at most"),
                 ("soak: mapped pages of the recording's arrays, growth [MB]",
                  _f(k["file_growth_mb"], ".1f"), f"{DTYPE.itemsize} B a sample")]
    lines = [f"Measured {m['date']} on {m['platform']}, {m['cpus']} CPUs, Python {m['python']}.",
             "", "| figure | measured | target |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    if "rates" in r:
        lines += ["", rate_table(r["rates"]).rstrip("\n")]
    if "firmware" in r and r["firmware"].get("profile"):
        lines += ["", profile_table(r["firmware"]["profile"]).rstrip("\n")]
    return "\n".join(lines) + "\n"


CEILING_TARGETS = {"mpc+tdc": ">= 200", "fast-500": ">= 500", "fast-1000": ">= 1,000",
                   "none-2M": ">= 1,000", "pd": ">= 500"}


def _step_floor(v: dict[str, Any]) -> tuple[float | None, float | None]:
    """A rate's median control step [ms] and its round trip's floor [ms]; None for both when
    no answer came in time: no step was measured, and the floor would be the wire alone."""
    cycles = v["fw_cycles"]["p50"]
    if not (cycles and v.get("f_cpu")):
        return None, None
    return 1e3 * cycles / v["f_cpu"], v["rtt_limit_ms"]


def _rate_cell(v: dict[str, Any]) -> str:
    """One rate's outcome in a few words: its misses and round trip, or why it did not run
    (or stopped)."""
    if "skipped" in v:
        return f"skipped: {v['skipped']}"
    if v.get("steps") is None:
        return f"failed: {v.get('error')}"
    rtt = v["rtt_ms"]
    got = (f"{v['deadline_misses']:,} misses of {v['steps']:,}, RTT p50 / p99 "
           f"{_f(rtt['p50'], '.2f')} / {_f(rtt['p99'], '.2f')} ms (floor "
           f"{_f(_step_floor(v)[1], '.2f')})")
    return got if v.get("completed") else f"{got}; stopped: {v.get('error')}"


def rate_rows(rates: dict[str, Any]) -> list[tuple[str, str, str]]:
    """The main table's rows of the rate sweep: each firmware's ceiling and its fastest run
    that ran."""
    rows = []
    for key, fw in rates["firmwares"].items():
        rows.append((f"highest real-time rate without a deadline miss, {fw['label']}, "
                     f"{rates['duration_s']:g} s at {fw['baud']:,} baud [Hz]",
                     _f(fw["ceiling_hz"]), CEILING_TARGETS.get(key, "")))
        ran = [r for r, v in fw["by_rate"].items() if v.get("steps") is not None]
        if ran and float(ran[-1]) > 200:
            rows.append((f"real time {ran[-1]} Hz, {fw['label']}",
                         _rate_cell(fw["by_rate"][ran[-1]]), ""))
    return rows


def rate_table(rates: dict[str, Any]) -> str:
    """The rate sweep, one row per firmware and rate: misses, round trip against its floor
    (wire time plus the median control step), lateness, the control step; then where the
    bench's own time went, by stage."""
    lines = ["Rate sweep: real time against the virtual MCU, "
             f"{rates['duration_s']:g} s a rate:", "",
             "| firmware | baud | rate [Hz] | deadline misses | RTT p50 / p99 [ms] | RTT floor "
             "[ms] | lateness p99 [us] | control step [ms] |", "|---|---|---|---|---|---|---|---|"]
    stages = ["", "The bench's time per step by stage, p50 / p99 [us] (docs/bench.md, \"Where "
              "the microseconds go\"):", "",
              "| firmware | baud | rate [Hz] | " + " | ".join(STAGES) + " |",
              "|---|---|---|" + "---|" * len(STAGES)]
    for fw in rates["firmwares"].values():
        head = f"| {fw['label']} | {fw['baud']:,} "
        for rate, v in fw["by_rate"].items():
            if v.get("steps") is None:
                lines.append(f"{head}| {rate} | {_rate_cell(v)} | | | | |")
                continue
            rtt, late = v["rtt_ms"], v["lateness_us"]
            step, floor = _step_floor(v)
            misses = f"{v['deadline_misses']:,} of {v['steps']:,}"
            if v.get("skipped_periods"):
                misses += f" ({v['skipped_periods']} skipped)"
            causes = [f"{n} {c}" for n, c in (v.get("late_replies") or {}).items() if c]
            if v["deadline_misses"] and causes:
                misses += f" (late: {', '.join(causes)})"
            if not v.get("completed"):
                misses += f" (stopped: {v.get('error')})"
            lines.append(f"{head}| {rate} | {misses} | {_f(rtt['p50'], '.2f')} / "
                         f"{_f(rtt['p99'], '.2f')} | {_f(floor, '.2f')} | "
                         f"{_f(late['p99'])} | {_f(step, '.2f')} |")
            st = v.get("host_stages_us") or {}
            cells = [f"{_f(st[n]['p50'], '.1f')} / {_f(st[n]['p99'], '.1f')}" if n in st
                     else "" for n in STAGES]
            stages.append(f"{head}| {rate} | " + " | ".join(cells) + " |")
    return "\n".join(lines + stages) + "\n"


STAGE_LABELS = {
    "tdc": "TDC estimate h_hat (gyro rate and its difference)",
    "estimator": "estimator (acceleration compensation, complementary filter, speed)",
    "predictor": "predictor (sine, cosine and model at the estimate, the horizon's linear carry)",
    "upper": "upper layer (model carried to the prediction, desired acceleration, torque + TDC)",
    "motor": "motor inversion (current, limit, voltage, duty)",
    "output": "output (torque history, state for the next step, duty in Q15)",
    "qp": "hmpc: the QP's torque box and gradient (fixed point), warm start",
    "fgm": "hmpc: the QP's fast-gradient iterations (fixed point)",
}


def _profile_label(key: str) -> str:
    return f"predict_delay {key}" if key.isdigit() else f"{key} (push)"


def profile_table(profile: dict[str, Any]) -> str:
    """The control step's cycles by stage (benchmarks.stage_profile), one pair of columns per
    profiled run: median / max, and the stage's share of the median step ("-" where the
    run's mode has no such stage)."""
    pds = list(profile)

    def pm(v: dict[str, float] | None, keys: tuple[str, ...] = ("p50", "max")) -> str:
        return "-" if v is None else " / ".join(_f(v[k]) for k in keys)

    def row(label: str, cell: Callable[[dict[str, Any]], tuple[str, str]]) -> str:
        return f"| {label} | " + " | ".join(" | ".join(cell(profile[d])) for d in pds) + " |"

    lines = ["Cycle profile of the control step (simavr; stage marks in GPIOR0, "
             "hil-vmcu --profile):", "",
             "| stage | " + " | ".join(f"{_profile_label(d)}: median / max | share"
                                     for d in pds) + " |",
             "|---" * (1 + 2 * len(pds)) + "|"]
    def stage(p: dict[str, Any], name: str) -> tuple[str, str]:
        v = p["stages"][name]
        return ("-", "") if v["max"] == 0 else (pm(v), f"{100 * v['share']:.0f} %")

    for name, label in STAGE_LABELS.items():
        lines.append(row(label, lambda p, n=name: stage(p, n)))
    lines += [row("**marked step** (first mark to the last)", lambda p: (pm(p["marked"]), "")),
              row("ACTUATE cycles (Timer1, the same steps)", lambda p: (pm(p["actuate"]), "")),
              row("ACTUATE minus marked step, per step: min / median / max",
                  lambda p: (pm(p.get("actuate_minus_marked"), ("min", "p50", "max")), ""))]
    return "\n".join(lines) + "\n"


def cmd_bench(args: argparse.Namespace) -> int:
    from hil_bench import benchmarks as b
    from hil_bench.errors import UserError
    from hil_bench.rundir import check_out_dir, write_text
    from hil_bench.runner import stop
    from hil_bench.runner.stop import StopSignals
    from hil_bench.runner.stop import exit_code as stop_exit_code

    q = args.quick
    parts = [p.strip() for p in args.only.split(",") if p.strip()]
    bad = [p for p in parts if p not in PARTS]
    if bad:
        raise UserError(f"--only: unknown part {bad[0]!r} (known: {', '.join(PARTS)})")
    if "soak" in parts and not (math.isfinite(args.soak_minutes) and args.soak_minutes > 0):
        raise UserError(f"--soak-minutes {args.soak_minutes:g}: must be a positive number "
                        "of minutes")
    rate_s = args.rate_seconds if args.rate_seconds is not None else (2.0 if q else 60.0)
    if "rates" in parts and not (math.isfinite(rate_s) and rate_s > 0):
        raise UserError(f"--rate-seconds {rate_s:g}: must be a positive number of seconds")
    check_out_dir(args.out, "--out")
    result: dict[str, Any] = {"machine": machine()}
    runners = {
        "sil": lambda: b.bench_sil(steps=1000 if q else 5000, repeats=3 if q else 5),
        "link": lambda: b.bench_link(frames=5000 if q else 50_000, repeats=3 if q else 5),
        "firmware": lambda: b.bench_firmware(duration=2.0 if q else 10.0),
        "soak": lambda: b.bench_soak(args.soak_minutes),
        "lanes": lambda: b.bench_lanes(duration=2.0 if q else 10.0, points=16 if q else 128,
                                       single=4 if q else 16),
        "sweep": lambda: b.bench_sweep(duration=2.0 if q else 10.0, seeds=2 if q else 256),
        "realtime": lambda: b.bench_realtime(duration=2.0 if q else 60.0),
        "rates": lambda: b.bench_rates(duration=rate_s, rates=(100.0, 200.0) if q else b.RATES,
                                       more=() if q else b.CEILING_RATES),
    }
    with StopSignals():  # a signal ends the part under way; the parts done are written
        for part in parts:
            print(f"bench: {part} ...", file=sys.stderr, flush=True)
            figures = runners[part]()
            if stop.requested():
                break
            result[part] = figures
    result["stopped_by"] = stop.requested()
    md = table(result)
    write_json(args.out / "bench.json", result)
    write_text(args.out / "bench.md", md)
    print(md)
    if result["stopped_by"]:
        print(f"stopped by {result['stopped_by']}: {len(result) - 2} of {len(parts)} parts")
    print(f"written: {args.out}/bench.json, {args.out}/bench.md")
    return stop_exit_code(result["stopped_by"])
