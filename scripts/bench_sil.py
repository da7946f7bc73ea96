#!/usr/bin/env python3
"""Benchmark: SIL steps per second (plant + host build of the C core) and the plant alone.

Prints medians of several repeats measured side by side in one process (one core). Target
(issue 2): at least 10,000 SIL steps/s, 100x real time at 100 Hz.
"""

from __future__ import annotations

import argparse
import statistics
import time

from hil_bench.config import load_run
from hil_bench.core import Core, params_for_run
from hil_bench.plant import Plant
from hil_bench.sil import run_sil


def plant_only(steps: int) -> float:
    """The plant replaying the duties of a closed-loop run, so it stays up and integrates."""
    run = load_run("paper-delay2", duration_s=steps / 100)
    duties = run_sil(run)[0][["duty_l", "duty_r"]].tolist()
    plant = Plant(run)
    t = time.perf_counter()
    for dl, dr in duties:
        plant.sense()
        plant.advance(dl, dr)
    assert not plant.fell
    return steps / (time.perf_counter() - t)


def core_only(steps: int) -> float:
    run = load_run("paper-delay2")
    core, frame = Core(params_for_run(run)), Plant(run).sense()
    t = time.perf_counter()
    for _ in range(steps):
        core.step(frame)
    return steps / (time.perf_counter() - t)


def sil(steps: int) -> float:
    run = load_run("paper-delay2", duration_s=steps / 100)
    t = time.perf_counter()
    run_sil(run)
    return steps / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rows = {"sil (plant + C core + recording)": sil, "plant alone": plant_only,
            "C core alone (ctypes call)": core_only}
    results: dict[str, list[float]] = {k: [] for k in rows}
    for _ in range(args.repeats):  # interleaved, so machine noise hits all alike
        for name, fn in rows.items():
            results[name].append(fn(args.steps))
    print(f"{'what':36s} {'median steps/s':>15s} {'min':>10s} {'max':>10s}  x real time")
    for name, v in results.items():
        med = statistics.median(v)
        print(f"{name:36s} {med:15,.0f} {min(v):10,.0f} {max(v):10,.0f}  {med / 100:8.0f}x")
    sil_med = statistics.median(results["sil (plant + C core + recording)"])
    print(f"target >= 10,000 SIL steps/s: {'met' if sil_med >= 10000 else 'NOT met'}")


if __name__ == "__main__":
    main()
