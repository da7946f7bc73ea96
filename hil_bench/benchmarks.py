"""The project's benchmarks: each returns its figures as a dict; ``hil-bench bench`` runs
them and writes bench.json and a Markdown table (docs: README "Performance").

Speeds are medians of repeats measured side by side in one process (the machines are shared
and noisy); timing figures of real-time runs are percentiles over every sample of the run.
"""

from __future__ import annotations

import dataclasses
import re
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil_bench.config import load_run

BAUDS = (115_200, 250_000, 500_000, 1_000_000)
PERIOD_CYCLES = 160_000  # 10 ms at 16 MHz
RAM_SIZE = 2048  # ATmega328P SRAM


def _median_rate(fn: Callable[[], int], repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


# --- software in the loop -------------------------------------------------------------


def bench_sil(steps: int = 5000, repeats: int = 5) -> dict[str, Any]:
    """SIL steps/s (plant + C core + recording), the plant alone, the core alone."""
    from hil_bench.core import Core, params_for_run
    from hil_bench.plant import Plant
    from hil_bench.sil import run_sil

    run = load_run("paper-delay2", duration_s=steps / 100)
    duties = run_sil(run)[0][["duty_l", "duty_r"]].tolist()
    frame = Plant(run).sense()

    def sil() -> int:
        run_sil(run)
        return steps

    def plant() -> int:  # replaying a closed-loop run's duties, so it stays up
        p = Plant(run)
        for dl, dr in duties:
            p.sense()
            p.advance(dl, dr)
        return steps

    def core() -> int:
        c = Core(params_for_run(run))
        for _ in range(steps):
            c.step(frame)
        return steps

    fns = {"sil_steps_per_s": sil, "plant_steps_per_s": plant, "core_steps_per_s": core}
    rates: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):  # interleaved, so machine noise hits all alike
        for k, fn in fns.items():
            rates[k].append(_median_rate(fn, 1))
    return {k: statistics.median(v) for k, v in rates.items()}


# --- protocol -------------------------------------------------------------------------


def bench_link(frames: int = 50_000, repeats: int = 5) -> dict[str, Any]:
    """Python encode and decode rates of SENSOR and ACTUATE frames; wire times per baud."""
    from hil_bench.link.protocol import (
        Actuate,
        MsgType,
        Sensor,
        StreamDecoder,
        encode_frame,
        wire_len,
        wire_time_s,
    )

    makers = {
        "sensor": lambda k: Sensor(k * 10_000, k % 2000 - 1000, 300 - k % 600, 16384, k, -k),
        "actuate": lambda k: Actuate(k & 0xFFFF, k % 32767, -(k % 32767), 1, 60_000 + k % 1000,
                                     0.01 * (k % 100), -2.5, 0.125),
    }
    out: dict[str, Any] = {}
    for name, make in makers.items():
        msgs = [make(k) for k in range(frames)]
        wires = [encode_frame(m, k) for k, m in enumerate(msgs)]

        def encode(msgs: list[Any] = msgs) -> int:
            for k, m in enumerate(msgs):
                encode_frame(m, k)
            return frames

        def decode(wires: list[bytes] = wires) -> int:
            dec = StreamDecoder()
            got = sum(len(dec.feed(w)) for w in wires)
            assert got == frames and dec.counts.errors == 0
            return frames

        out[f"{name}_encode_per_s"] = _median_rate(encode, repeats)
        out[f"{name}_decode_per_s"] = _median_rate(decode, repeats)
    round_bytes = wire_len(MsgType.SENSOR) + wire_len(MsgType.ACTUATE)
    out["wire_ms"] = {
        str(b): {"sensor": 1e3 * wire_time_s(wire_len(MsgType.SENSOR), b),
                 "actuate": 1e3 * wire_time_s(wire_len(MsgType.ACTUATE), b),
                 "round": 1e3 * wire_time_s(round_bytes, b)}
        for b in BAUDS
    }
    return out


# --- firmware on the virtual MCU ------------------------------------------------------


def _sizes(elf: Path) -> tuple[int, int]:
    res = subprocess.run(["avr-size", "-A", str(elf)], check=True, capture_output=True,
                         text=True).stdout
    sec = {m[1]: int(m[2]) for m in re.finditer(r"^(\.\w+)\s+(\d+)", res, re.M)}
    return sec[".text"] + sec[".data"], sec[".data"] + sec[".bss"] + sec.get(".noinit", 0)


def bench_firmware(duration: float = 10.0) -> dict[str, Any]:
    """Control-step cycles over paper-delay2 closed loop in lockstep, flash, RAM, stack
    high-water mark, and the virtual MCU's lockstep speed for the 100 Hz loop."""
    from hil_bench.bench.hil import HilOptions, run_on_vmcu
    from hil_bench.records import load_arrays

    run = load_run("paper-delay2", duration_s=duration)
    with tempfile.TemporaryDirectory() as tmp:
        s = run_on_vmcu(run, HilOptions(port="", target="vmcu", mode="lockstep",
                                        status_line=False, rerun=False), Path(tmp))
        cycles = load_arrays(tmp)["fw_cycles"].astype(float)
    flash, ram = _sizes(Path(s["firmware"]["elf"]))
    stack_free = (s["mcu_status"] or {}).get("stack_free")
    return {
        "cycles_p50": float(np.median(cycles)),
        "cycles_max": float(cycles.max()),
        "cycles_share_of_period_max": float(cycles.max()) / PERIOD_CYCLES,
        "flash_bytes": flash,
        "static_ram_bytes": ram,
        "stack_high_water_bytes": None if stack_free is None else RAM_SIZE - ram - stack_free,
        "lockstep_x_realtime": s["duration_s"] / s["wall_s"],  # the loop, not start-up
        "fell": s["fell"],
    }


# --- real time ------------------------------------------------------------------------


def _run_at_rate(rate_hz: float, duration: float) -> dict[str, Any]:
    """A real-time run of paper-delay2 at ``rate_hz`` (firmware built for that rate)."""
    from hil_bench.bench.hil import HilOptions, run_on_vmcu

    run = load_run("paper-delay2", duration_s=duration)
    if rate_hz != run.vehicle.sampling.rate_hz:
        sampling = dataclasses.replace(run.vehicle.sampling, rate_hz=rate_hz)
        run = dataclasses.replace(run, vehicle=dataclasses.replace(run.vehicle,
                                                                   sampling=sampling))
    with tempfile.TemporaryDirectory() as tmp:
        return run_on_vmcu(run, HilOptions(port="", target="vmcu", mode="realtime",
                                           rate_hz=rate_hz, status_line=False, rerun=False),
                           Path(tmp))


def bench_realtime(duration: float = 10.0, rates: tuple[float, ...] = (100.0, 200.0, 250.0)
                   ) -> dict[str, Any]:
    """Lateness and round trip at 100 Hz against the computed floor; the highest rate of
    ``rates`` that ran without a deadline miss."""
    out: dict[str, Any] = {"by_rate": {}}
    for rate in rates:
        s = _run_at_rate(rate, duration if rate == rates[0] else min(duration, 5.0))
        out["by_rate"][str(int(rate))] = {
            "deadline_misses": s["deadline_misses"], "steps": s["steps"], "fell": s["fell"],
            "rtt_ms": s["rtt_ms"], "rtt_limit_ms": s["rtt_limit_ms"],
            "lateness_us": s["lateness_us"],
        }
    zero = [float(r) for r, v in out["by_rate"].items() if v["deadline_misses"] == 0]
    out["highest_zero_miss_rate_hz"] = max(zero) if zero else None
    out["at_100hz"] = out["by_rate"][str(int(rates[0]))]
    return out


# --- soak -----------------------------------------------------------------------------


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def bench_soak(minutes: float = 30.0) -> dict[str, Any]:
    """A long real-time run against the virtual MCU (rerun recording on): deadline misses,
    lateness p99.9 and the bench process's memory (RSS sampled every 10 s by a thread that
    sleeps in between)."""
    import threading

    from hil_bench.bench.hil import HilOptions, run_on_vmcu
    from hil_bench.records import load_arrays

    samples: list[tuple[float, float]] = []
    done = threading.Event()

    def sample() -> None:
        t0 = time.monotonic()
        while not done.wait(10.0):
            samples.append((time.monotonic() - t0, _rss_mb()))

    th = threading.Thread(target=sample, daemon=True)
    run = load_run("paper-delay2", duration_s=minutes * 60.0)
    with tempfile.TemporaryDirectory() as tmp:
        th.start()
        try:
            s = run_on_vmcu(run, HilOptions(port="", target="vmcu", mode="realtime",
                                            status_line=False), Path(tmp))
        finally:
            done.set()
        late = load_arrays(tmp)["lateness_us"].astype(float)
    after_warmup = [m for t, m in samples if t >= 60.0] or [m for _, m in samples]
    return {
        "minutes": minutes,
        "steps": s["steps"],
        "fell": s["fell"],
        "deadline_misses": s["deadline_misses"],
        "failsafe_events": s["failsafe_events"],
        "lateness_us_p99": float(np.percentile(late, 99)),
        "lateness_us_p999": float(np.percentile(late, 99.9)),
        "lateness_us_max": float(late.max()),
        "rtt_ms": s["rtt_ms"],
        "rss_mb_after_1_min": after_warmup[0] if after_warmup else None,
        "rss_mb_end": after_warmup[-1] if after_warmup else None,
        "rss_growth_mb": (after_warmup[-1] - after_warmup[0]) if after_warmup else None,
    }
