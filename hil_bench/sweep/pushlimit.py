"""The largest push a controller survives: a 0.1 s horizontal pulse at the body's COG, its
impulse found by bisection over SIL runs (or, for a foreign firmware ELF, lockstep runs of
it in the virtual MCU), each impulse's seeds run as points on the sweep engine's Dask
workers (docs/sweeps.md). An impulse is survived when no seed falls.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hil_bench.config import RunConfig, apply_values
from hil_bench.errors import UserError
from hil_bench.plant.dynamics import linearise, push_input
from hil_bench.plant.plant import PlantParams
from hil_bench.sweep.engine import dask_client, run_batch, run_points, warm_up
from hil_bench.sweep.results import ResultStore
from hil_bench.sweep.spec import Point, seeded

PULSE_S = 0.1  # the push's length [s]: impulse = force x PULSE_S
# What the runs at the limit reached, worst seed: what limited the controller (the plant's
# pitch, the estimate's error, the torque, the steps the lower layer clipped).
AT_LIMIT = ("max_abs_pitch_deg", "max_abs_est_error_deg", "max_abs_torque_nm",
            "saturated_steps")
START_NS = 50.0  # the first impulse tried [N s], doubled until a seed falls
MAX_NS = 5000.0  # the push table's force limit (1e5 N) times PULSE_S, with margin


def points(cfg: RunConfig, impulse_ns: float, seeds: list[int],
           elf: Path | None = None) -> list[Point]:
    """One point per seed (SIL, or ``elf`` in the virtual MCU): the scenario's [push] made
    a PULSE_S pulse of impulse_ns."""
    pushed = apply_values(cfg, {"push.force_n": impulse_ns / PULSE_S,
                                "push.duration_s": PULSE_S}, "push-limit")
    return seeded(pushed, {"impulse_ns": impulse_ns}, seeds, _target(elf), elf)


def _target(elf: Path | None) -> str:
    return "sil" if elf is None else "vmcu"


class _Trials:
    """Runs an impulse's seeds on the client (None: in this process, as lanes) and
    remembers how many runs it took."""

    def __init__(self, client: Any, cfg: RunConfig, seeds: list[int], store: ResultStore,
                 elf: Path | None = None):
        self.client, self.cfg, self.seeds, self.store = client, cfg, seeds, store
        self.elf = elf
        self.mode: int | None = None  # the foreign firmware's, from its runs' HELLO
        self.runs = 0
        self.worst: dict[float, dict[str, float]] = {}  # impulse -> AT_LIMIT, worst seed

    def survives(self, impulse_ns: float) -> bool:
        todo = points(self.cfg, impulse_ns, self.seeds, self.elf)
        before = self.store.rows
        if self.client is None:
            self.store.append(run_batch(todo, "sil", None))
        else:
            run_points(self.client, todo, _target(self.elf), self.store, None, _Quiet())
        rows = self.store.table.slice(before).to_pylist()  # type: ignore[union-attr]
        failed = [r["error"] for r in rows if r["error"]]
        if failed:
            raise UserError(f"push-limit: a run at {impulse_ns:g} N s failed: {failed[0]}")
        self.runs += len(rows)
        self.mode = rows[0].get("firmware.mode", self.mode)
        self.worst[impulse_ns] = {k: max(r[k] for r in rows) for k in AT_LIMIT}
        up = sum(not r["fell"] for r in rows)
        print(f"push-limit: {impulse_ns:8.2f} N s: {up} of {len(rows)} seeds stayed up",
              file=sys.stderr)
        return up == len(rows)


class _Quiet:
    """run_points' progress: push-limit prints one line per impulse instead."""

    def add(self, rows: list[dict[str, Any]]) -> None:
        pass


def check(cfg: RunConfig, tol_ns: float) -> None:
    """What makes a search meaningless, refused before any work: a tolerance that is not a
    positive number (nan and inf never bisect), a push that does not end within the run."""
    if not (math.isfinite(tol_ns) and tol_ns > 0):
        raise UserError(f"--tol {tol_ns:g}: must be > 0 N s and finite")
    sc = cfg.scenario
    end = sc.push.time_s + PULSE_S
    if end > sc.duration_s:
        raise UserError(f"--duration {sc.duration_s:g}: the run ends before the push does "
                        f"(scenario {cfg.name}: the push at {sc.push.time_s:g} s, "
                        f"{PULSE_S:g} s long): give at least {end:g} s")


def push_limit(cfg: RunConfig, *, seeds: list[int], tol_ns: float, workers: int | None,
               scheduler: str | None = None, elf: Path | None = None) -> dict[str, Any]:
    """Bracket the limit by doubling from START_NS, then bisect to ``tol_ns``. Returns the
    largest impulse survived by every seed and the smallest one found to fell a seed, and
    what the runs at the limit reached (AT_LIMIT, the worst seed's). ``elf``: of that
    foreign firmware in the virtual MCU (``firmware`` then says what ran, ``controller``
    is None). SIL without ``workers`` or ``scheduler``: no cluster, each impulse's seeds
    as lanes in this process (a round is a fraction of a second; a cluster takes longer to
    start)."""
    check(cfg, tol_ns)
    here = elf is None and workers is None and scheduler is None
    with tempfile.TemporaryDirectory(prefix="hil-bench-push-limit-") as tmp, \
            (contextlib.nullcontext() if here else
             dask_client(workers or os.cpu_count() or 1, scheduler)) as client:
        if client is not None:
            client.run(warm_up)
        trials = _Trials(client, cfg, seeds, ResultStore(Path(tmp) / "results.parquet"), elf)
        if not trials.survives(0.0):
            who = cfg.scenario.controller.mode if elf is None else f"the firmware {elf}"
            raise UserError(f"push-limit: {who} falls without a push")
        lo, hi = 0.0, START_NS
        while trials.survives(hi):
            lo, hi = hi, 2.0 * hi
            if hi > MAX_NS:
                raise UserError(f"push-limit: still standing at {lo:g} N s: no limit below "
                                f"{MAX_NS:g} N s")
        while hi - lo > tol_ns:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if trials.survives(mid) else (lo, mid)
    sc = cfg.scenario
    foreign = elf is not None  # its controller is its own: firmware says what ran
    return {"controller": None if foreign else sc.controller.mode, "delay": sc.delay,
            "predict_delay": None if foreign else cfg.predict_delay,
            "firmware": {"kind": "foreign", "file": str(elf), "mode": trials.mode}
            if foreign else None, "impulse_ns": lo,
            "falls_at_ns": hi, "tol_ns": tol_ns, "runs": trials.runs, "seeds": seeds,
            "at_limit": trials.worst[lo],
            "scenario": cfg.name, "duration_s": sc.duration_s, "push_time_s": sc.push.time_s}


def current_limit_bound(cfg: RunConfig) -> float:
    """An upper bound [N s] on the PULSE_S push any controller could recover from under the
    current limit alone, for the plant linearised upright: its one unstable mode z (rate
    lam) must stay below beta tau_max / lam, or no torque within the limit brings it back.
    The best a controller can do is the full opposing torque from (1 + d) samples after
    the push begins (it sees the push at the next sample, the motors follow d later):
    z(PULSE_S) = eps F (e^(lam p) - 1) / lam - beta tau_max (e^(lam (p - t_r)) - 1) / lam,
    with beta, eps the torque's and the push's share of z. The duty limit, which takes
    torque away as the wheels speed up, only lowers the true figure."""
    pp = PlantParams.from_run(cfg)
    a4, b4 = linearise(pp.mech)  # state [x, theta, x', theta']: x does not enter
    a, b = np.array(a4)[1:, 1:], np.array(b4)[1:]
    e = np.array(push_input(pp.mech))[1:]
    lam_all, vecs = np.linalg.eig(a)
    k = int(np.argmax(lam_all.real))
    lam, left = float(lam_all[k].real), np.linalg.inv(vecs)[k].real
    beta, eps = abs(left @ b), abs(left @ e)
    tau_max = pp.motor.torque_at_limit
    p, t_r = PULSE_S, (1 + cfg.scenario.delay) * pp.period
    grow = math.expm1(lam * p) / lam
    force = beta * tau_max * (1.0 / lam + math.expm1(lam * (p - t_r)) / lam) / (eps * grow)
    return force * PULSE_S

