#!/usr/bin/env python3
"""Benchmark: the firmware on the virtual MCU (simavr), closed loop with the plant.

Prints control-step cycles (median, max over the scenario; target <= 48,000 = 30 % of the
10 ms period at 16 MHz), flash and static RAM, the stack high-water mark (stack painting,
from STATUS), and the virtual MCU's speed in lockstep mode for the 100 Hz loop (target >= 5x
real time), with the host's wall time per step.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import time
from pathlib import Path

import numpy as np

from hil_bench.config import load_run
from hil_bench.link import Actuate, Link, Sensor, open_transport
from hil_bench.plant import Plant
from hil_bench.vmcu import VirtualMCU

ROOT = Path(__file__).resolve().parent.parent
RAM_START, RAM_SIZE = 0x100, 2048  # ATmega328P SRAM


def build() -> tuple[int, int]:
    subprocess.run(["make", "-s", "-C", str(ROOT / "firmware"), "avr"], check=True,
                   capture_output=True)
    out = subprocess.run(["avr-size", "-A", str(ROOT / "firmware/build/avr/hil_fw.elf")],
                         check=True, capture_output=True, text=True).stdout
    sec = {m[1]: int(m[2]) for m in re.finditer(r"^(\.\w+)\s+(\d+)", out, re.M)}
    return sec[".text"] + sec[".data"], sec[".data"] + sec[".bss"] + sec.get(".noinit", 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="paper-delay2")
    ap.add_argument("--duration", type=float, default=10.0)
    args = ap.parse_args()
    flash, ram = build()
    run = load_run(args.scenario, duration_s=args.duration)
    plant = Plant(run)
    cycles = []
    with VirtualMCU(mode="lockstep") as mcu:
        link = Link(open_transport(mcu.port, 500_000))
        link.hello()
        t0 = time.perf_counter()
        for k in range(run.steps):
            f = plant.sense()
            link.send(Sensor(k * 10_000, f.gyro, f.acc_x, f.acc_z, f.enc_l, f.enc_r))
            a = link.recv_type(Actuate, 2.0).msg
            cycles.append(a.cycles)
            plant.advance(a.duty_l, a.duty_r)
        wall = time.perf_counter() - t0
        status = link.status()
    report = mcu.report
    stack_used = RAM_SIZE - ram - status.stack_free
    med, mx = float(np.median(cycles)), max(cycles)
    print(f"scenario {args.scenario}, {run.steps} steps, fell: {plant.fell}")
    print(f"control step cycles: median {med:,.0f}, max {mx:,} "
          f"({100 * med / 160_000:.1f} % / {100 * mx / 160_000:.1f} % of the 10 ms period; "
          f"target <= 48,000: {'met' if mx <= 48_000 else 'NOT met'})")
    print(f"flash {flash:,} / 16,384 bytes, static RAM {ram:,} / 1,024 bytes")
    print(f"stack high-water mark {stack_used} bytes (RAM never touched: {status.stack_free})")
    print(f"lockstep: {run.steps / wall:,.0f} steps/s = {run.steps * 0.01 / wall:.2f}x real time "
          f"for the bench loop (target >= 5x)")
    if report is not None:
        print(f"virtual MCU: {report.line}")


if __name__ == "__main__":
    main()
