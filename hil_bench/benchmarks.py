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
from typing import TYPE_CHECKING, Any

import numpy as np

from hil_bench.config import RunConfig, load_run
from hil_bench.link.protocol import DEFAULT_BAUD

if TYPE_CHECKING:
    from hil_bench.api import Result
    from hil_bench.vmcu import StepProfile

BAUDS = (115_200, 250_000, 500_000, 1_000_000)
RAM_SIZE = 2048  # ATmega328P SRAM
PROFILE_PREDICT_DELAYS = (0, 2)  # the paper's predictor, and the delay-aware one for d = 2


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
    from hil_bench.api import run_config
    from hil_bench.core import Core, params_for_run
    from hil_bench.plant import Plant

    run = load_run("paper-delay2", duration_s=steps / 100)
    duties = run_config(run).arrays[["duty_l", "duty_r"]].tolist()
    frame = Plant(run).sense()

    def sil() -> int:
        run_config(run)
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


def _profiled_run(run: RunConfig) -> tuple[Result, list[StepProfile], Path]:
    """A lockstep run of ``run`` against its firmware in a virtual MCU with the cycle profile
    on (the run opens it as a board on a port); the run, the profile's steps and the ELF."""
    from hil_bench.api import run_config
    from hil_bench.runner.targets import firmware_for
    from hil_bench.vmcu import VirtualMCU, read_profile

    elf = firmware_for(run, DEFAULT_BAUD)
    with tempfile.TemporaryDirectory(prefix="hil-bench-profile-") as tmp:
        path = Path(tmp) / "profile.txt"
        with VirtualMCU(elf, mode="lockstep", profile=path) as mcu:
            res = run_config(run, target=mcu.port, mode="lockstep")
        return res, read_profile(path), elf


def _p50_max(v: np.ndarray) -> dict[str, float]:
    return {"p50": float(np.median(v)), "max": float(v.max())}


def stage_profile(steps: list[StepProfile], actuate: np.ndarray) -> dict[str, Any]:
    """Cycles per stage (median and max over the steps, by hil_bench.core.STAGES name), of
    the whole marked step, and what the firmware's Timer1 count in ACTUATE adds to the
    marked step, step by step: the call, the function's entry and exit, the timer reads,
    an interrupt landing outside the marks, and Timer1's 8-cycle resolution."""
    from hil_bench.core import STAGES

    total = np.array([s.total for s in steps])
    out: dict[str, Any] = {"steps": len(steps), "stages": {}}
    for name, num in STAGES.items():
        if num == STAGES["end"]:
            continue
        v = np.array([s.stages.get(num, 0) for s in steps])
        out["stages"][name] = {**_p50_max(v), "share": float(np.median(v) / np.median(total))}
    out["marked"] = _p50_max(total)
    out["actuate"] = _p50_max(actuate)
    # per step, so only when every control step has its line (no reset, no cut-off step)
    if len(steps) == len(actuate):
        d = actuate - total
        out["actuate_minus_marked"] = {"min": float(d.min()), **_p50_max(d)}
    return out


def bench_firmware(duration: float = 10.0) -> dict[str, Any]:
    """Control-step cycles over paper-delay2 closed loop in lockstep, flash, RAM, stack
    high-water mark, and the virtual MCU's lockstep speed for the 100 Hz loop; the cycle
    profile of the step by stage with the paper's predictor (predict_delay 0) and with the
    delay-aware one (predict_delay 2)."""
    out: dict[str, Any] = {"profile": {}}
    for pd in PROFILE_PREDICT_DELAYS:
        res, steps, elf = _profiled_run(load_run("paper-delay2", duration_s=duration,
                                                 predict_delay=pd))
        s = res.summary
        cycles = res.arrays["fw_cycles"].astype(float)
        period_cycles = s["firmware"]["f_cpu"] / s["rate_hz"]
        out["profile"][str(pd)] = stage_profile(steps, cycles)
        figures = {"cycles_p50": float(np.median(cycles)), "cycles_max": float(cycles.max()),
                   "cycles_share_of_period_max": float(cycles.max()) / period_cycles,
                   "fell": s["fell"]}
        if pd:
            out[f"predict_delay_{pd}"] = figures
            continue
        flash, ram = _sizes(elf)
        stack_free = (s["mcu_status"] or {}).get("stack_free")
        out.update(figures, flash_bytes=flash, static_ram_bytes=ram,
                   stack_high_water_bytes=None if stack_free is None
                   else RAM_SIZE - ram - stack_free,
                   lockstep_x_realtime=s["duration_s"] / s["wall_s"])  # the loop, not start-up
    return out


# --- real time ------------------------------------------------------------------------


def _run_at_rate(rate_hz: float, duration: float, baud: int = DEFAULT_BAUD,
                 rerun: bool = False) -> dict[str, Any]:
    """A real-time run of paper-delay2 at ``rate_hz`` and ``baud`` (firmware built for both:
    the configured rate is replaced, as a scenario written for that rate would give it)."""
    from hil_bench.api import run_config

    run = load_run("paper-delay2", duration_s=duration)
    if rate_hz != run.vehicle.sampling.rate_hz:
        sampling = dataclasses.replace(run.vehicle.sampling, rate_hz=rate_hz)
        run = dataclasses.replace(run, vehicle=dataclasses.replace(run.vehicle,
                                                                   sampling=sampling))
    with tempfile.TemporaryDirectory() as tmp:
        return run_config(run, target="vmcu", mode="realtime", baud=baud, out=Path(tmp) / "run",
                          rerun=rerun).summary


def _timing(s: dict[str, Any]) -> dict[str, Any]:
    keys = ("deadline_misses", "steps", "fell", "rtt_ms", "rtt_limit_ms", "lateness_us",
            "logging_share", "cpu_s", "wall_s", "fw_cycles")
    return {**{k: s[k] for k in keys}, "f_cpu": s["firmware"]["f_cpu"]}


def bench_realtime(duration: float = 60.0, rates: tuple[float, ...] = (200.0, 500.0, 1000.0),
                   fast_baud: int = 1_000_000, rate_duration: float = 5.0) -> dict[str, Any]:
    """Lateness, round trip against the computed floor and the loop's share of time spent
    recording, over ``duration`` s at 100 Hz and 500,000 baud (the main job, rerun on); then
    the highest of ``rates`` at ``fast_baud`` that ran without a deadline miss. A rate whose
    period is shorter than the control step cannot keep up: the bench then stops on a dead
    link, which is recorded as that rate's outcome."""
    from hil_bench.errors import RunError

    out: dict[str, Any] = {"at_100hz": _timing(_run_at_rate(100.0, duration, rerun=True)),
                           "fast_baud": fast_baud, "by_rate": {}}
    for rate in rates:
        try:
            r = _timing(_run_at_rate(rate, rate_duration, baud=fast_baud))
        except RunError as e:  # e.g. a period shorter than the control step
            r = {"deadline_misses": None, "error": str(e), "period_ms": 1e3 / rate}
        out["by_rate"][str(int(rate))] = r
    zero = [float(r) for r, v in out["by_rate"].items() if v["deadline_misses"] == 0]
    if out["at_100hz"]["deadline_misses"] == 0:
        zero.append(100.0)
    out["highest_zero_miss_rate_hz"] = max(zero) if zero else None
    return out


# --- sweeps on Dask ---------------------------------------------------------------------


SWEEP_SPEC = """[sweep]
scenario = "paper-delay2"
target = "sil"
duration_s = {duration}
seeds = {seeds}

[grid]
controller = ["mpc", "mpc+tdc"]
delay = [0, 1, 2, 3]
"""


def bench_sweep(duration: float = 10.0, seeds: int = 16, repeats: int = 2) -> dict[str, Any]:
    """A SIL sweep (2 controllers x 4 delays x ``seeds`` seeds) on 1 and on 2 local
    workers, alternately ``repeats`` times: points/s and plant steps/s of each (the
    cluster's start-up left out), and the ratio of their medians."""
    from hil_bench.sweep.driver import run_sweep

    rates: dict[int, list[dict[str, float]]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "bench.toml"
        spec.write_text(SWEEP_SPEC.format(duration=duration, seeds=seeds))
        for i in range(repeats):
            for workers in (1, 2):
                s = run_sweep(spec, workers=workers, out=Path(tmp) / f"w{workers}-{i}")
                rates[workers].append({"points_per_s": s["points_per_s"],
                                       "steps_per_s": s["steps_per_s"]})
    med = {w: {k: statistics.median(r[k] for r in v) for k in ("points_per_s", "steps_per_s")}
           for w, v in rates.items()}
    return {"points": 8 * seeds, "steps_per_point": int(duration * 100),
            "one_worker": med[1], "two_workers": med[2],
            "scaling": med[2]["points_per_s"] / med[1]["points_per_s"]}


# --- soak -----------------------------------------------------------------------------


def _memory_mb() -> dict[str, float]:
    """The process's resident memory [MB]: all of it, its heap and other anonymous memory,
    and the file pages it maps (the recording's memory-mapped arrays)."""
    keys = {"VmRSS": "rss", "RssAnon": "anon", "RssFile": "file"}
    out = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            name = line.split(":")[0]
            if name in keys:
                out[keys[name]] = int(line.split()[1]) / 1024.0
    return out


def bench_soak(minutes: float = 30.0) -> dict[str, Any]:
    """A long real-time run against the virtual MCU (rerun recording on): deadline misses,
    lateness p99.9 and the bench process's memory (RSS sampled every 10 s by a thread that
    sleeps in between)."""
    import threading

    from hil_bench.api import run_config

    samples: list[tuple[float, dict[str, float]]] = []
    done = threading.Event()

    def sample() -> None:
        t0 = time.monotonic()
        while not done.wait(10.0):
            samples.append((time.monotonic() - t0, _memory_mb()))

    th = threading.Thread(target=sample, daemon=True)
    run = load_run("paper-delay2", duration_s=minutes * 60.0)
    with tempfile.TemporaryDirectory() as tmp:
        th.start()
        try:
            res = run_config(run, target="vmcu", mode="realtime", out=Path(tmp) / "run")
        finally:
            done.set()
        s = res.summary
        late = res.arrays["lateness_us"].astype(float)
    warm = [m for t, m in samples if t >= 60.0] or [m for _, m in samples]
    first, last = (warm[0], warm[-1]) if warm else ({}, {})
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
        "logging_share": s["logging_share"],
        # after the first minute (imports, first allocations): growth is what a leak shows
        "memory_mb_after_1_min": first or None,
        "memory_mb_end": last or None,
        "rss_growth_mb": last["rss"] - first["rss"] if warm else None,
        "anon_growth_mb": last["anon"] - first["anon"] if warm else None,
        "file_growth_mb": last["file"] - first["file"] if warm else None,
    }
