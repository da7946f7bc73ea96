"""The fault table (docs/faults.md): what the paper's controller (paper-delay2: mpc+tdc,
d = 2, the rider's eq. 32 lean) does under each plant fault of hil_bench.plant.faults, in
SIL, as Dask sweeps. Fixed cases: a fault at t = 2 s to the end of the run, the freeze kinds
also as bursts. Thresholds: for each graded fault a grid of its parameter (or of a burst's
length), refined between the harshest value every seed survives and the first value some
seed falls at, in runs of --duration and again of --long seconds (near a threshold runs
fall late). The fault-free run and a few traces also run here, for the figure and the
figures the sweep's rows do not hold (a run's last seconds).

    .venv/bin/python scripts/fault_table.py            # make faults
    .venv/bin/python scripts/fault_table.py --seeds 1 --long 0 --no-docs   # a quick look

Results are kept in OUT/results.parquet (a second run resumes); the figure goes to
docs/figures/faults-traces.png unless --no-docs. docs/faults.md is the page's prose as
written, with each generated part between markers, ``<!-- fault_table: NAME -->`` and
``<!-- /fault_table -->``: the script replaces only what lies between them (BLOCKS) and
leaves the rest as it is (--no-docs: prints the page instead).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import functools
import math
import os
import re
import statistics
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import hil_bench
from hil_bench.api import run_config
from hil_bench.commands.common import exit_code
from hil_bench.config import RunConfig, Vehicle, apply_values, load_run
from hil_bench.errors import UserError
from hil_bench.expect import line
from hil_bench.paths import DOCS_DIR, ROOT
from hil_bench.plant.faults import KINDS
from hil_bench.plant.sensors import INT16_MAX
from hil_bench.plots import Series, export_panels
from hil_bench.records import load_arrays
from hil_bench.rundir import write_text
from hil_bench.sweep.resume import resumed
from hil_bench.sweep.spec import Point, seeded

DOC = DOCS_DIR / "faults.md"
BASE = "paper-delay2"
FAULT_T = 2.0  # every fault starts here: the controller has settled on the rider's lean
BURSTS = (0.1, 0.5, 2.0)
FREEZE = ("gyro_stuck", "accel_stuck", "encoder_dropout")
# controller.toml values every run gets while the second table is measured: issue 22's
# estimator and lower layer (docs/controller.md), beside the defaults
NEW = {"estimator.kind": "kinematic", "lower.current": "observed"}
VALUES: dict[str, Any] = {}


def base_run(**kw: Any) -> RunConfig:
    """The base scenario with the command line's controller values."""
    cfg = load_run(BASE, **kw)
    return apply_values(cfg, VALUES, "command line") if VALUES else cfg


REFINE = 5  # values put between a sweep's last survived and first fallen value
FIGURE = "faults-traces.png"
LATE_S = 5.0  # the fixed cases' late torque: over the run's last 5 s
RINGING = 3.0  # a late torque rms this many times the fault-free one: the loop rings

UNITS = {"value_dps": "deg/s", "std_dps": "deg/s rms", "full_scale_dps": "deg/s",
         "full_scale_g": "g", "loss": "probability", "factor": "x nominal", "v_bat": "V",
         "i_max": "A"}


def effects(v: Vehicle) -> dict[str, str]:
    """What each kind does to the raw sensors or the motors (the doc's first table), with
    the vehicle's own ranges and ratings."""
    gyro, acc = v.sensors.gyro.lsb_per_dps, v.sensors.accel.lsb_per_g
    volts, amps = f"{v.driver.v_bat:g}", f"{v.driver.i_max:g}"
    return {
        "gyro_stuck": "the raw gyro repeats the last sample's reading (bias and noise included)",
        "gyro_bias": "adds value_dps to the gyro's rate, on top of the seed's turn-on bias",
        "gyro_noise": "adds white noise of std_dps rms per sample to the gyro's rate (a random "
                      "stream of its own: the sensor's usual noise stays as it was)",
        "gyro_saturation": "clips the raw gyro at +-full_scale_dps (the part's own range: "
                           f"+-{INT16_MAX / gyro:.0f} deg/s, {gyro:g} LSB per deg/s)",
        "accel_stuck": "both accelerometer axes repeat the last sample's readings",
        "accel_saturation": "clips both accelerometer axes at +-full_scale_g (the part's own "
                            f"range: +-{INT16_MAX / acc:.0f} g); upright, z reads about 1 g, "
                            "so below 1 g it clips at every sample",
        "encoder_dropout": "the encoder's count stops: every edge is lost; lost edges stay lost "
                           "when the fault ends (the count keeps the offset)",
        "encoder_miscount": "each edge of the encoder is lost with probability loss; lost edges "
                            "stay lost",
        "motor_weak": "the motor's torque constant and back-EMF x factor (0: no torque, the "
                      "current still flows)",
        "motor_dead": "the winding is open: no current, no torque, no back-EMF",
        "battery_sag": "the H-bridge's supply drops to v_bat; the controller still divides its "
                       f"voltage demand by the configured {volts} V, so a motor gets "
                       f"v_bat/{volts} of the voltage asked for",
        "current_limit": "the H-bridge channel's current limit drops to i_max (configured: "
                         f"{amps} A); the controller still plans with {amps} A",
    }


@dataclass(frozen=True)
class Case:
    """One fault of a run (kind None: no fault)."""

    kind: str | None = None
    value: float | None = None  # the kind's one parameter
    side: str | None = None
    burst_s: float | None = None  # None: to the end of the run

    def events(self) -> list[dict[str, Any]] | None:
        if self.kind is None:
            # A zero gyro bias: the very same run (the sensors' path is the fault-free one),
            # but with an event, so its recovered_within_s is measured like the faults'.
            return [{"t": FAULT_T, "fault": {"kind": "gyro_bias", "value_dps": 0.0}}]
        fault: dict[str, Any] = {"kind": self.kind}
        if self.value is not None:
            fault[KINDS[self.kind].param] = self.value
        if self.side is not None:
            fault["side"] = self.side
        if self.burst_s is not None:
            fault["duration_s"] = self.burst_s
        return [{"t": FAULT_T, "fault": fault}]

    def label(self) -> str:
        if self.kind is None:
            return "no fault"
        text = f"`{self.kind}`"
        if self.value is not None:
            text += f" {KINDS[self.kind].param} = {self.value:g}"
        if self.side is not None:
            text += f", {self.side}"
        return text + (f", {self.burst_s:g} s burst" if self.burst_s is not None else "")


@dataclass(frozen=True)
class Sweep:
    """A graded fault: its grid, mild to harsh, and what the threshold is called."""

    what: str
    kind: str
    grid: tuple[float, ...]
    unit: str = ""
    side: str | None = None
    burst: bool = False  # the grid is a burst's length, not the kind's parameter

    def case(self, v: float) -> Case:
        if self.burst:
            return Case(self.kind, side=self.side, burst_s=float(v))
        return Case(self.kind, float(v), self.side)

    def key(self, v: float) -> float:
        """Harsher is larger."""
        return v if self.grid[-1] > self.grid[0] else -v


BIAS = (0.5, 1, 2, 3, 5, 7, 10, 15, 20, 30, 50, 100)
LOSS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9, 1.0)
SWEEPS = (
    Sweep("gyro bias step, positive", "gyro_bias", BIAS, "deg/s"),
    Sweep("gyro bias step, negative", "gyro_bias", tuple(-b for b in BIAS), "deg/s"),
    Sweep("gyro noise", "gyro_noise", (0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100), "deg/s rms"),
    Sweep("gyro full scale", "gyro_saturation",
          (500, 100, 20, 5, 2, 1, 0.5, 0.2, 0.1, 0.05, 0.02), "deg/s"),
    Sweep("gyro stuck, burst length", "gyro_stuck",
          (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1, 2, 4), "s", burst=True),
    Sweep("accelerometer stuck, burst length", "accel_stuck", (0.1, 0.2, 0.5, 1, 2, 4), "s",
          burst=True),
    Sweep("accelerometer full scale", "accel_saturation",
          (2, 1.5, 1.2, 1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.05), "g"),
    Sweep("both encoders dropped, burst length", "encoder_dropout", (0.1, 0.2, 0.5, 1, 2, 4),
          "s", burst=True),
    Sweep("encoder edge loss, both", "encoder_miscount", LOSS),
    Sweep("encoder edge loss, left", "encoder_miscount", LOSS, side="left"),
    Sweep("motor torque factor, left", "motor_weak",
          (0.9, 0.7, 0.5, 0.3, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.0), side="left"),
    Sweep("motor torque factor, both", "motor_weak",
          (0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)),
    Sweep("battery voltage", "battery_sag", (44, 40, 36, 32, 28, 24, 20, 16, 12, 8, 4), "V"),
    Sweep("current limit, both", "current_limit", (60, 40, 30, 20, 16, 12, 10, 8, 5, 2), "A"),
    Sweep("current limit, left", "current_limit",
          (40, 20, 10, 5, 2, 1, 0.5, 0.2, 0.1, 0.05, 0.02, 0.01), "A", side="left"),
)


def fixed_cases() -> list[Case]:
    out = [Case(), Case("gyro_bias", 2.0)]
    for kind in FREEZE:
        out += [Case(kind, burst_s=b) for b in BURSTS] + [Case(kind)]
    return out + [Case("encoder_dropout", side="left"), Case("motor_dead", side="left"),
                  Case("motor_dead")]


# --- running ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Stats:
    """A case over its seeds."""

    n: int
    up: int  # seeds that stayed up to the end
    pitch: float | None  # median max |pitch| of the seeds that stayed up [deg]
    est: float | None  # median max |estimate - pitch|, the same seeds [deg]
    recovered: float | None  # median recovered_within_s, the same seeds (inf: not settled)
    torque: float | None  # median max |summed motor torque|, the same seeds [N m]
    fall: float | None  # median fall time of the seeds that fell [s]


@functools.cache  # both rounds build every point again
def config(case: Case, duration: float) -> RunConfig:
    return base_run(duration_s=duration, events=case.events())


def points_of(cases: Iterable[Case], duration: float, seeds: int) -> dict[Case, list[Point]]:
    return {case: seeded(config(case, duration), {"case": case.label(), "run_s": duration},
                         range(1, seeds + 1), "sil") for case in cases}


def run(points: list[Point], out: Path, workers: int, record: Path | None = None
        ) -> dict[str, dict[str, Any]]:
    """Every point's row by its id; the points not yet in OUT/results.parquet computed (and,
    with ``record``, those whose run directory under it is missing)."""
    rows = resumed(points, "sil", out, workers=workers, record=record)
    failed = [rows[p.point_id]["error"] for p in points if rows[p.point_id]["error"]]
    if failed:  # a table with holes would read as a result: stop
        raise SystemExit(f"fault_table: {len(failed)} points failed, the first: {failed[0]}")
    return rows


def late_torque(pts: list[Point], rows: dict[str, dict], record: Path) -> float | None:
    """Median over the seeds that stayed up of the summed motor torque's rms over the run's
    last LATE_S: what max |pitch| and recovered_within_s do not show, a loop left ringing."""
    out = []
    for p in pts:
        if not rows[p.point_id]["fell"]:
            a = load_arrays(record / p.point_id)
            n = int(LATE_S * p.cfg.vehicle.sampling.rate_hz)
            out.append(float(np.sqrt(np.mean(a["motor_torque"][-n:] ** 2))))
    return _median(out)


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def stats(rows: list[dict[str, Any]]) -> Stats:
    up = [r for r in rows if not r["fell"]]
    # Only for the seeds that stayed up: a fallen run's pitch lies still at 25 deg, and
    # summary.json then calls it recovered (see docs/faults.md, "A fault check in CI").
    rec = [math.inf if r.get("recovered_within_s") is None else r["recovered_within_s"]
           for r in up]
    return Stats(len(rows), len(up), _median([r["max_abs_pitch_deg"] for r in up]),
                 _median([r["max_abs_est_error_deg"] for r in up]), _median(rec),
                 _median([r["max_abs_torque_nm"] for r in up]),
                 _median([r["fall_time_s"] for r in rows if r["fell"]]))


def stats_of(pts: dict[Case, list[Point]], rows: dict[str, dict]) -> dict[Case, Stats]:
    return {c: stats([rows[p.point_id] for p in ps]) for c, ps in pts.items()}


# --- thresholds ------------------------------------------------------------------------


@dataclass(frozen=True)
class Threshold:
    ok: float | None  # the harshest value every seed survived (and every milder one)
    bad: float | None  # the first harsher value: some seed fell (None: none did)
    up_bad: int  # seeds up at bad
    again: list[float]  # values harsher than bad that every seed survived again


def threshold(sw: Sweep, by_value: dict[float, Stats]) -> Threshold:
    order = sorted(by_value, key=sw.key)
    ok = None
    for i, v in enumerate(order):
        s = by_value[v]
        if s.up < s.n:
            again = [w for w in order[i + 1:] if by_value[w].up == by_value[w].n]
            return Threshold(ok, v, s.up, again)
        ok = v
    return Threshold(ok, None, 0, [])


def refine(sw: Sweep, t: Threshold) -> list[float]:
    """REFINE values between t.ok and t.bad: geometric where both have one sign."""
    if t.ok is None or t.bad is None:
        return []
    a, b = t.ok, t.bad
    f = [(i + 1) / (REFINE + 1) for i in range(REFINE)]
    vs = [a * (b / a) ** x for x in f] if a * b > 0 else [a + (b - a) * x for x in f]
    lo, hi = sorted((sw.key(a), sw.key(b)))
    return sorted({float(f"{v:.3g}") for v in vs if lo < sw.key(float(f"{v:.3g}")) < hi})


@dataclass
class Measured:
    fixed: dict[Case, Stats]
    late: dict[Case, float | None]  # the fixed cases' late_torque [N m]
    sweeps: dict[tuple[Sweep, float], dict[float, Stats]]  # (sweep, run length) -> by value
    runs: int
    workers: int


def sweep_points(grids: dict[tuple[Sweep, float], list[float]], seeds: int
                 ) -> dict[tuple[Sweep, float], dict[float, list[Point]]]:
    return {(sw, d): {v: points_of([sw.case(v)], d, seeds)[sw.case(v)] for v in vs}
            for (sw, d), vs in grids.items()}


def flat(pts: dict[Any, list[Point]]) -> list[Point]:
    return [p for ps in pts.values() for p in ps]


def measure(args: argparse.Namespace) -> Measured:
    """The fixed cases (their run directories kept, for the late torque), the coarse grids,
    then the grids refined in each bracket: three rounds on the cluster."""
    durations = [args.duration] + ([args.long] if args.long else [])
    record = args.out / "points"
    fixed = points_of(fixed_cases(), args.duration, args.seeds)
    rows = run(flat(fixed), args.out, args.workers, record)
    late = {c: late_torque(ps, rows, record) for c, ps in fixed.items()}
    grids = {(sw, d): [float(v) for v in sw.grid] for sw in SWEEPS for d in durations}
    pts = sweep_points(grids, args.seeds)
    rows = run([p for by_v in pts.values() for p in flat(by_v)], args.out, args.workers)
    for key, by_v in pts.items():
        grids[key] += refine(key[0], threshold(key[0], stats_of(by_v, rows)))
    pts = sweep_points(grids, args.seeds)
    swept = [p for by_v in pts.values() for p in flat(by_v)]
    rows = run(swept, args.out, args.workers)
    return Measured(stats_of(fixed, rows), late,
                    {key: stats_of(by_v, rows) for key, by_v in pts.items()},
                    len({p.point_id for p in flat(fixed) + swept}), args.workers)


# --- the figure ------------------------------------------------------------------------

TRACES = (Case("gyro_bias", 5.0), Case("gyro_stuck", burst_s=0.2),
          Case("accel_stuck", burst_s=2.0), Case("motor_dead", side="left"))
RING = TRACES[1]  # the case whose torque the figure shows, also under the paper's MPC alone
FINAL_S = 1.0  # the traces' final means: over the run's last second


@dataclass(frozen=True)
class Final:
    """Seed 1's run near its end: means over the last FINAL_S, the torque over LATE_S."""

    pitch: float  # [deg]
    speed: float  # [m/s]
    pitch_std: float  # over LATE_S [deg]
    torque_rms: float  # over LATE_S [N m]
    torque_peak: float  # over LATE_S [N m]
    torque_hz: float  # the torque's strongest frequency over LATE_S [Hz]


@dataclass
class Traces:
    """Seed 1's arrays (in this process: a few runs; the sweep's rows have no time series)."""

    tdc: dict[Case, np.ndarray]  # the TRACES, no fault and the 2 deg/s bias, as in the tables
    mpc: np.ndarray  # RING under the paper's MPC without TDC


def traces(duration: float) -> Traces:
    cases = (Case(), Case("gyro_bias", 2.0), *TRACES)
    mpc = base_run(controller="mpc", duration_s=duration, events=RING.events())
    return Traces({c: run_config(config(c, duration)).arrays for c in cases},
                  run_config(mpc).arrays)


def final(a: np.ndarray, rate_hz: float) -> Final:
    tail, late = a[-int(FINAL_S * rate_hz):], a[-int(LATE_S * rate_hz):]
    tq = late["motor_torque"]
    spectrum = np.abs(np.fft.rfft(tq - tq.mean()))
    return Final(float(np.degrees(tail["pitch"].mean())), float(tail["speed"].mean()),
                 float(np.degrees(late["pitch"].std())), float(np.sqrt(np.mean(tq**2))),
                 float(np.abs(tq).max()),
                 float(np.fft.rfftfreq(len(tq), 1.0 / rate_hz)[spectrum.argmax()]))


def figure(path: Path, tr: Traces) -> Path:
    """True and estimated pitch of the TRACES, the speeds under the first, RING's torque."""
    panels = []
    for case in TRACES:
        a = tr.tdc[case]
        panels.append((f"{case.label().replace('`', '')}: pitch [deg]",
                       [Series("true", a["t"], np.degrees(a["pitch"])),
                        Series("estimate", a["t"], np.degrees(a["est_pitch"].astype(float)))]))
    a = tr.tdc[TRACES[0]]
    panels.insert(1, (f"{TRACES[0].label().replace('`', '')}: speed [m/s]",
                      [Series("true", a["t"], a["speed"]),
                       Series("estimate", a["t"], a["est_speed"].astype(float))]))
    a = tr.tdc[RING]
    panels.insert(3, (f"{RING.label().replace('`', '')}: motor torque [N m]",
                      [Series("mpc+tdc", a["t"], a["motor_torque"]),
                       Series("mpc", tr.mpc["t"], tr.mpc["motor_torque"])]))
    return export_panels(path, f"{BASE}, seed 1, fault at t = {FAULT_T:g} s", panels)


# --- the doc ---------------------------------------------------------------------------


def num(v: float | None, fmt: str = ".2f") -> str:
    return "-" if v is None or not math.isfinite(v) else format(v, fmt)


def row_cells(s: Stats) -> list[str]:
    return [f"{s.up}/{s.n}", num(s.pitch), num(s.est), num(s.recovered), num(s.fall)]


HEAD = "| up | max \\|pitch\\| [deg] | est. error [deg] | recovered [s] | falls at [s] |"


def fixed_table(m: Measured) -> list[str]:
    lines = [f"| fault (from t = {FAULT_T:g} s) " + HEAD + f" torque rms, last {LATE_S:g} s "
             "[N m] |", "|---" * 7 + "|"]
    return lines + [f"| {c.label()} | " + " | ".join(row_cells(s)) + f" | {num(m.late[c], '.0f')} |"
                    for c, s in m.fixed.items()]


def bound(sw: Sweep, by_value: dict[float, Stats]) -> list[str]:
    """Survives up to, max |pitch| there, first fall: as table cells."""
    t = threshold(sw, by_value)
    if t.ok is None:
        ok, pitch = f"none (falls at {sw.grid[0]:g})", "-"
    else:
        ok, pitch = f"{t.ok:g} {sw.unit}".strip(), num(by_value[t.ok].pitch)
    if t.bad is None:
        return [ok + " (the whole grid)", pitch, "-"]
    again = f"; all up again at {', '.join(f'{v:g}' for v in t.again)}" if t.again else ""
    return [ok, pitch, f"{t.bad:g} ({t.up_bad} up){again}"]


def threshold_table(m: Measured, durations: list[float]) -> list[str]:
    head = "| fault | grid, mild to harsh |" + "".join(
        f" survives, {d:g} s | max \\|pitch\\| there [deg] | first fall, {d:g} s |"
        for d in durations)
    lines = [head, "|---" * (2 + 3 * len(durations)) + "|"]
    for sw in SWEEPS:
        grid = f"{sw.grid[0]:g} .. {sw.grid[-1]:g} {sw.unit}".strip()
        cells = [c for d in durations for c in bound(sw, m.sweeps[(sw, d)])]
        lines.append(f"| {sw.what} (`{sw.kind}`) | {grid} | " + " | ".join(cells) + " |")
    return lines


def detail_tables(m: Measured, durations: list[float]) -> list[str]:
    lines = []
    more = durations[1:]
    for sw in SWEEPS:
        by = [m.sweeps[(sw, d)] for d in durations]
        values = sorted(set().union(*by), key=sw.key)
        param = "burst [s]" if sw.burst else f"{KINDS[sw.kind].param} [{sw.unit or '-'}]"
        extra = "".join(f" up, {d:g} s | falls at, {d:g} s |" for d in more)
        lines += ["", f"### {sw.what} (`{sw.kind}`)", "",
                  f"| {param} " + HEAD + extra, "|---" * (6 + 2 * len(more)) + "|"]
        for v in values:
            cells = row_cells(by[0][v]) if v in by[0] else ["(not run)"] + [""] * 4
            for b in by[1:]:
                cells += [f"{b[v].up}/{b[v].n}", num(b[v].fall)] if v in b else ["", ""]
            lines.append(f"| {v:g} | " + " | ".join(cells) + " |")
    return lines


def kinds_table() -> list[str]:
    effect = effects(base_run().vehicle)
    lines = ["| kind | parameter [unit] | side | bit | what it does |", "|---" * 5 + "|"]
    for name, k in KINDS.items():
        param = f"`{k.param}` [{UNITS[k.param]}]" if k.param else "-"
        side = "left / right / both (default)" if k.sided else "-"
        lines.append(f"| `{name}` | {param} | {side} | {k.bit} | {effect[name]} |")
    return lines


@dataclass
class Facts:
    """What the findings are built from."""

    m: Measured
    d: float  # the main run length [s]
    long: float  # the second run length [s], 0: none
    tau: float  # the complementary filter's time constant [s]
    v_bat: float  # the configured battery voltage [V]
    k_series: float  # the series motor's torque constant [N m/A^2]
    gyro_noise: float  # the gyro's own white noise [deg/s rms]
    i_max: float  # the configured current limit [A]
    finals: dict[Case, Final]  # seed 1's run near its end, of the traces' cases
    mpc: Final  # the same of RING under the paper's MPC alone

    def sweep(self, what: str, d: float | None = None) -> tuple[Threshold, dict[float, Stats]]:
        sw = next(s for s in SWEEPS if s.what == what)
        by_value = self.m.sweeps[(sw, d or self.d)]
        return threshold(sw, by_value), by_value

    def ok(self, what: str) -> str:
        return num(self.sweep(what)[0].ok, "g")


def findings(f: Facts) -> list[str]:
    """What the numbers say, each sentence built from them."""
    out = [overview(f), ringing(f), gyro_bias(f), gyro_other(f), accel(f), encoders(f),
           motors(f), power(f)]
    return out + ([run_length(f)] if f.long else [])


def overview(f: Facts) -> str:
    up = [c.label() for c, s in f.m.fixed.items() if c.kind and s.up == s.n]
    down = [c.label() for c, s in f.m.fixed.items() if s.up == 0]
    whole = [sw.what for sw in SWEEPS if f.sweep(sw.what)[0].bad is None]
    return (f"Of the fixed cases, every seed stays up to the end of the {f.d:g} s run under: "
            + "; ".join(up) + ". No seed stays up under: " + "; ".join(down) + ". A whole "
            "grid is survived by: " + (", ".join(whole) or "none") + ".")


def ringing(f: Facts) -> str:
    quiet = f.m.late[Case()]
    loud = [f"{c.label()} ({num(v, '.0f')})" for c, v in f.m.late.items()
            if v is not None and quiet and v > RINGING * quiet]
    r, rec = f.finals[RING], f.sweep("gyro stuck, burst length")[1].get(RING.burst_s or 0.0)
    tdc = (quiet is not None and r.torque_rms > RINGING * quiet
           and f.mpc.torque_rms < RINGING * quiet)
    cap = 2 * f.k_series * f.i_max**2
    return (f"Some faults leave the loop ringing, a sustained oscillation that outlasts a "
            f"burst: over the run's last "
            f"{LATE_S:g} s the summed motor torque's rms (median of the seeds that stayed up) "
            f"is {num(quiet, '.0f')} N m without a fault, and more than {RINGING:g} times "
            f"that after " + ("; ".join(loud) or "none") + f". In seed 1 after "
            f"{RING.label()} the torque swings at {r.torque_hz:.1f} Hz with peaks of "
            f"{r.torque_peak:.0f} N m (both motors at their {f.i_max:g} A limit give "
            f"{cap:.0f} N m) and an rms of {r.torque_rms:.0f} N m, while the pitch's standard "
            f"deviation is {r.pitch_std:.2f} deg (no fault: "
            f"{f.finals[Case()].pitch_std:.2f} deg); the paper's MPC without TDC, after the "
            f"same burst: {f.mpc.torque_rms:.0f} N m rms."
            + (" So the ringing is a state of the TDC loop, not of the sensors (the fault has "
               "ended)." if tdc else "")
            + " Neither max |pitch| nor `recovered_within_s`"
            + (f" ({num(rec.recovered)} s here, median)" if rec else "") + " shows it.")


def gyro_bias(f: Facts) -> str:
    t, by_v = f.sweep("gyro bias step, positive")
    b2, b5, none = f.m.fixed[Case("gyro_bias", 2.0)], by_v.get(5.0), f.m.fixed[Case()]
    f0, f2 = f.finals[Case()], f.finals[Case("gyro_bias", 2.0)]
    f5 = f.finals[Case("gyro_bias", 5.0)]
    return (f"A gyro bias step b moves the complementary filter's pitch estimate by about "
            f"b x tau (tau = comp_tau_s = {f.tau:g} s, where the accelerometer's correction "
            f"balances the biased integration): the estimator error reaches {num(b2.est)} "
            f"deg at 2 deg/s" + (f" and {num(b5.est)} deg at 5 deg/s" if b5 else "")
            + f". The controller balances the wrong pitch (max |pitch| {num(b2.pitch)} deg at "
            f"2 deg/s against {num(none.pitch)} deg without a fault), and the vehicle does "
            f"not hold its place: over the last second (seed 1) it rolls at {f2.speed:+.2f} "
            f"m/s with a 2 deg/s bias and {f5.speed:+.2f} m/s with 5 deg/s, against "
            f"{f0.speed:+.2f} m/s without a fault, its true pitch then {f2.pitch:+.2f} and "
            f"{f5.pitch:+.2f} deg against {f0.pitch:+.2f} deg. So `recovered_within_s` "
            f"({num(b2.recovered)} s at 2 deg/s) says the pitch settled, not that the fault "
            f"went unnoticed. Steps up to {f.ok('gyro bias step, positive')} and "
            f"{f.ok('gyro bias step, negative')} deg/s are survived in {f.d:g} s runs"
            + (f"; at {num(t.bad, 'g')} deg/s {t.up_bad} seeds stay up" if t.bad else "") + ".")


def gyro_other(f: Facts) -> str:
    t, _ = f.sweep("gyro stuck, burst length")
    fs, by_v = f.sweep("gyro full scale")
    at, gs = by_v.get(fs.ok) if fs.ok is not None else None, f.m.fixed[Case("gyro_stuck")]
    return (f"A frozen gyro takes the rate feedback away (the k_rate term and the filter's "
            f"integration see a constant): held to the end it falls "
            f"{num(fall_after(gs))} s after the onset (median); bursts up to "
            f"{num(t.ok, 'g')} s are survived by every seed, {num(t.bad, 'g')} s by "
            f"{t.up_bad}. The gyro's full scale can drop to {num(fs.ok, 'g')} deg/s"
            + (f" (max |pitch| {num(at.pitch)} deg there, {num(f.m.fixed[Case()].pitch)} "
               "without a fault)" if at else "")
            + f". Extra gyro noise is survived up to {f.ok('gyro noise')} deg/s rms (the "
            f"part's own: {f.gyro_noise:g}).")


def accel(f: Facts) -> str:
    t, _ = f.sweep("accelerometer stuck, burst length")
    fs, by_v = f.sweep("accelerometer full scale")
    at = by_v.get(fs.ok) if fs.ok is not None else None
    a = f.m.fixed[Case("accel_stuck")]
    return (f"A frozen accelerometer leaves the gyro's integration corrected toward a stale "
            f"reading: held to the end it falls {num(fall_after(a))} s after the onset "
            f"(median, {a.up}/{a.n} up); bursts up to {num(t.ok, 'g')} s are survived. A "
            f"full scale below 1 g clips the z axis (about 1 g upright) at every sample, so "
            f"the accelerometer's pitch, atan2(-f_x, f_z), comes out too large; it is "
            f"survived down to {num(fs.ok, 'g')} g"
            + (f" (max |pitch| {num(at.pitch)} deg there)" if at else "") + ".")


def encoders(f: Facts) -> str:
    both, one = f.m.fixed[Case("encoder_dropout")], f.m.fixed[Case("encoder_dropout",
                                                                       side="left")]
    t, _ = f.sweep("both encoders dropped, burst length")
    loss, by_v = f.sweep("encoder edge loss, both")
    at = by_v[loss.ok].pitch if loss.ok is not None else None
    return (f"The speed estimate is the mean of the two encoders' wheel rates plus the gyro's "
            f"rate, so lost edges shrink the speed feedback: an edge loss of "
            f"{num(loss.ok, 'g')} on both encoders is survived, but barely (max |pitch| "
            f"{num(at)} deg there), on one encoder up to {f.ok('encoder edge loss, left')} "
            f"(1: the encoder frozen). Both "
            f"encoders frozen to the end: {both.up}/{both.n} up, falling "
            f"{num(fall_after(both))} s after the onset (median); bursts up to "
            f"{num(t.ok, 'g')} s are survived. One frozen encoder: {one.up}/{one.n} up.")


def motors(f: Facts) -> str:
    dead1, dead2 = f.m.fixed[Case("motor_dead", side="left")], f.m.fixed[Case("motor_dead")]
    t1, t2 = f.sweep("motor torque factor, left")[0], f.sweep("motor torque factor, both")[0]
    lower = t1.ok is not None and t2.ok is not None and half(t1.ok) < t2.ok
    i1 = f.sweep("current limit, left")[0].ok
    cap1 = None if i1 is None else f.k_series * i1**2  # one series motor at i1
    why = (": lower than the both-sides threshold, so the summed torque alone does not "
           "decide it; `motor_weak` scales the back-EMF with the torque, and these sweeps do "
           "not separate the two" if lower else "")
    return (f"Motors: with both weakened the controller survives a torque factor down to "
            f"{num(t2.ok, 'g')}, with one down to {num(t1.ok, 'g')} (a summed torque of "
            f"{num(half(t1.ok))} of nominal{why}). One dead motor: {dead1.up}/{dead1.n} up, "
            f"falling {num(fall_after(dead1))} s after the onset (median), while a motor "
            f"left with {num(t1.ok, 'g')} of its torque, or a channel limited to "
            f"{f.ok('current limit, left')} A (at most {num(cap1, '.2f')} N m), keeps every "
            f"seed up over {f.d:g} s: the one-sided case sits at an edge where a small "
            f"torque decides. Both dead: falling {num(fall_after(dead2))} s after the onset.")


def power(f: Facts) -> str:
    (tb, _), cur = f.sweep("battery voltage"), f.sweep("current limit, both")[0].ok
    bat = tb.ok
    sharp = (f" The threshold is sharp: at {tb.bad:g} V no seed stays up." if tb.bad is not None
             and tb.up_bad == 0 else "")
    volts = None if bat is None else bat / f.v_bat
    cap = None if cur is None else 2 * f.k_series * cur**2
    return (f"A sagging battery is a torque fault too: the controller still divides its "
            f"voltage by {f.v_bat:g} V, so at the lowest voltage survived, {num(bat, 'g')} V, "
            f"a motor gets {num(volts)} of the voltage asked for and, the series motor's "
            f"torque going with the current squared, about "
            f"{num(None if volts is None else volts**2)} of the torque at standstill (both "
            f"motors weakened: survived down to {f.ok('motor torque factor, both')})." + sharp
            + f" A current limit on both channels is survived down to {num(cur, 'g')} A (a "
            f"summed torque of "
            f"at most 2 K i_max^2 = {num(cap, '.1f')} N m, while without a fault it peaks at "
            f"{num(f.m.fixed[Case()].torque, '.1f')} N m).")


def run_length(f: Facts) -> str:
    lower = [sw for sw in SWEEPS if _lower(sw, f.m, f.d, f.long)]
    late = []
    for sw in lower:
        t, by_v = f.sweep(sw.what, f.long)
        late.append(f"{sw.what}: first fall at {t.bad:g}, at t = {num(by_v[t.bad].fall, '.1f')}"
                    " s" if t.bad is not None else sw.what)
    return (f"A longer run finds lower thresholds: in {f.long:g} s runs {len(lower)} of the "
            f"{len(SWEEPS)} are lower, and their new falls come late (median fall time; "
            + ("; ".join(late) or "none") + f"). Design against the {f.long:g} s columns.")


def fall_after(s: Stats) -> float | None:
    return None if s.fall is None else s.fall - FAULT_T


def half(factor: float | None) -> float | None:
    return None if factor is None else (1.0 + factor) / 2.0


def _lower(sw: Sweep, m: Measured, d: float, long: float) -> bool:
    """The longer run's threshold is milder than the shorter's."""
    a, b = threshold(sw, m.sweeps[(sw, d)]), threshold(sw, m.sweeps[(sw, long)])
    if b.ok is None or a.ok is None:
        return b.ok is None and a.ok is not None
    return sw.key(b.ok) < sw.key(a.ok)


def facts(m: Measured, args: argparse.Namespace, tr: Traces) -> Facts:
    base = base_run()
    rate = base.vehicle.sampling.rate_hz
    return Facts(m, args.duration, args.long, base.controller.estimator.comp_tau_s,
                 base.vehicle.driver.v_bat, base.vehicle.motor.series_K,
                 base.vehicle.sensors.gyro.noise_dps,
                 base.vehicle.driver.i_max, {c: final(a, rate) for c, a in tr.tdc.items()},
                 final(tr.mpc, rate))


def blocks(m: Measured, args: argparse.Namespace, tr: Traces, ci: list[CiRun],
           wall: float) -> dict[str, list[str]]:
    """The page's generated parts, by the name of their markers in docs/faults.md."""
    durations = [args.duration] + ([args.long] if args.long else [])
    runs: list[str] = []
    for i, r in enumerate(ci):
        runs += (["", f"# with {r.kind}:"] if i else []) + r.lines + [f"exit code {r.code}"]
    return {
        "kinds": kinds_table(),
        "method": [
            f"Generated by `make faults` (`scripts/fault_table.py`) on {dt.date.today()}: "
            f"{m.runs:,} SIL runs on a local Dask cluster of {m.workers} workers, {wall:.0f} "
            f"s in all (cluster start-ups and the figure included). Base: `{BASE}` (mpc+tdc, "
            f"motor delay d = 2, the rider's eq. 32 lean), {args.duration:g} s runs, seeds "
            f"1..{args.seeds} (the sensors' noise and the gyro's turn-on bias differ). Every "
            f"fault starts at t = {FAULT_T:g} s and lasts to the end of the run unless it is "
            "a burst."],
        "fixed": fixed_table(m),
        "thresholds": ([f"The {args.long:g} s columns: the same sweeps in {args.long:g} s "
                        "runs.", ""] if args.long else []) + threshold_table(m, durations),
        "findings": [f"- {s}" for s in findings(facts(m, args, tr))],
        "figure": [
            f"![true and estimated pitch under faults](figures/{FIGURE})", "",
            f"`docs/figures/{FIGURE}`: seed 1's true and estimated pitch under "
            + "; ".join(c.label() for c in TRACES) + f"; the speeds under "
            f"{TRACES[0].label()}; the summed motor torque under {RING.label()}, with and "
            "without TDC."],
        "ci-scenario": ["```toml", *CI_TOML.rstrip().splitlines(), "```"],
        "ci-lines": ["```", *runs, "```"],
        "ci-torque": [
            f"The frozen gyro stays up and within 5 deg, but leaves the loop ringing "
            f"(Findings; the torque's rms over the last {LATE_S:g} s: {ci[0].late_rms:.0f} "
            f"N m, {ci[1].late_rms:.0f} with `{ci[1].kind}`), which the torque check "
            "catches."],
        "detail": [
            f"Every value run, mild to harsh: the columns of the fixed cases for the "
            f"{args.duration:g} s runs" + (f", then the {args.long:g} s runs' seeds up and "
                                           "fall time" if args.long else "")
            + "; `(not run)`: a value refined in the other run length only.",
            *detail_tables(m, durations)],
    }


# A generated part of the page: its name, then its lines, which fill() replaces.
BLOCK = re.compile(r"^<!-- fault_table: ([\w-]+) -->\n.*?^<!-- /fault_table -->$",
                   re.S | re.M)
OPEN, CLOSE = "<!-- fault_table:", "<!-- /fault_table -->"
MARKER = re.compile(r"^<!-- /?fault_table", re.M)  # a marker starts its line; prose may cite one


def check_markers(doc: str, names: Iterable[str], where: Path) -> None:
    """``doc`` has one pair of markers for each of ``names`` and no others (checked before
    any work, so that a page the script cannot fill is said at once)."""
    found = [m.group(1) for m in BLOCK.finditer(doc)]
    if len(MARKER.findall(doc)) != 2 * len(found):
        raise UserError(f"{where}: a '{OPEN} NAME -->' marker without its '{CLOSE}' (each "
                        "on a line of its own)")
    for name in found:
        if found.count(name) > 1:
            raise UserError(f"{where}: the block '{name}' is marked twice")
    missing, unknown = set(names) - set(found), set(found) - set(names)
    if missing or unknown:
        what = (f"no markers for {', '.join(sorted(missing))}" if missing
                else f"unknown block {', '.join(sorted(unknown))}")
        raise UserError(f"{where}: {what} (the blocks: {', '.join(names)})")


def fill(doc: str, parts: dict[str, list[str]], where: Path) -> str:
    """``doc`` with what lies between each pair of markers replaced by its part, and every
    line outside the markers as it was."""
    check_markers(doc, parts, where)

    def body(m: re.Match[str]) -> str:
        text = "\n".join(parts[m.group(1)]).strip("\n")
        return f"{OPEN} {m.group(1)} -->\n\n{text}\n\n{CLOSE}"

    return BLOCK.sub(body, doc)


CI_TOML = """\
# ci/gyro-glitch.toml
description = "paper-delay2 with a 0.1 s frozen gyro at t = 2 s"
duration_s = 10.0
delay = 2

[controller]
mode = "mpc+tdc"

[lean]
kind = "eq32"

[[events]]
t = 2.0
fault = { kind = "gyro_stuck", duration_s = 0.1 }

[expect]
fell = false
max_abs_pitch_deg = { lt = 5.0 }
recovered_within_s = { le = 1.5 }
max_abs_torque_nm = { lt = 300.0 }   # the ringing's peaks reach the current limit
"""


@dataclass(frozen=True)
class CiRun:
    kind: str
    lines: list[str]  # the PASS / FAIL lines
    code: int  # the exit code hil-bench sim gives
    late_rms: float  # the summed motor torque's rms over the run's last LATE_S [N m]


def ci_runs() -> list[CiRun]:
    """CI_TOML as written, and with a frozen accelerometer instead, run as a file."""
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("gyro_stuck", "accel_stuck"):
            path = Path(tmp) / "gyro-glitch.toml"
            path.write_text(CI_TOML.replace('"gyro_stuck"', f'"{kind}"'))
            res = hil_bench.run(str(path))
            tq = res.arrays["motor_torque"][-int(LATE_S * res.summary["rate_hz"]):]
            out.append(CiRun(kind, [line(r) for r in res.summary["expectations"]],
                             exit_code(res.summary), float(np.sqrt(np.mean(tq**2)))))
    return out


# --- main ------------------------------------------------------------------------------


BLOCKS = ("kinds", "method", "fixed", "thresholds", "findings", "figure", "ci-scenario",
          "ci-lines", "ci-torque", "detail", "new-estimator")


def measure_new(args: argparse.Namespace) -> Measured:
    """The same fixed cases and sweeps with NEW (results kept in OUT/new)."""
    VALUES.update(NEW)
    config.cache_clear()  # its configurations are the defaults'
    try:
        return measure(argparse.Namespace(**{**vars(args), "out": args.out / "new"}))
    finally:
        VALUES.clear()
        config.cache_clear()


def new_estimator_block(m: Measured, new: Measured, args: argparse.Namespace) -> list[str]:
    """Today's estimator and lower layer against NEW: seeds up and the estimate's error in
    the fixed cases, the thresholds, and which faults one survives that the other does not."""
    durations = [args.duration] + ([args.long] if args.long else [])
    n = args.seeds
    lines = ["| fault (from t = 2 s) | up, today | up, new | est. error today [deg] "
             "| est. error new [deg] |", "|---" * 5 + "|"]
    gained, lost = [], []
    for c, s in m.fixed.items():
        t = new.fixed[c]
        lines.append(f"| {c.label()} | {s.up}/{s.n} | {t.up}/{t.n} | {num(s.est, '.2f')} | "
                     f"{num(t.est, '.2f')} |")
        if t.up == n > s.up:
            gained.append(c.label())
        if s.up == n > t.up:
            lost.append(c.label())
    lines += ["", "| fault | " + " | ".join(f"survives, {d:g} s, today | new" for d in durations)
              + " |", "|---" * (1 + 2 * len(durations)) + "|"]
    for sw in SWEEPS:
        cells = [c for d in durations for c in (bound(sw, m.sweeps[(sw, d)])[0],
                                                bound(sw, new.sweeps[(sw, d)])[0])]
        lines.append(f"| {sw.what} (`{sw.kind}`) | " + " | ".join(cells) + " |")
    lines += ["", "Every seed up with the new estimator and lower layer, not with today's: "
              + (", ".join(gained) or "none") + ". The reverse: "
              + (", ".join(lost) or "none") + "."]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--long", type=float, default=30.0, help="second run length, 0: none")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "faults")
    ap.add_argument("--no-docs", action="store_true")
    args = ap.parse_args()
    t0 = time.monotonic()
    try:
        check_markers(DOC.read_text(), BLOCKS, DOC)
        m = measure(args)
        m_new = measure_new(args)
        tr, ci = traces(args.duration), ci_runs()
        if not args.no_docs:
            print(f"figure: {figure(DOCS_DIR / 'figures' / FIGURE, tr)}")
        both = dataclasses.replace(m, runs=m.runs + m_new.runs)  # the method counts both
        parts = blocks(both, args, tr, ci, time.monotonic() - t0)
        parts["new-estimator"] = new_estimator_block(m, m_new, args)
        page = fill(DOC.read_text(), parts, DOC)
        if args.no_docs:
            print(page, end="")
            return 0
        write_text(DOC, page)
    except UserError as e:
        sys.exit(f"fault_table: {e}")
    print(f"written: {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
