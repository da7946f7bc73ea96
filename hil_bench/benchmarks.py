"""The project's benchmarks: each returns its figures as a dict; ``hil-bench bench`` runs
them and writes bench.json and a Markdown table (docs: README "Performance").

Speeds are medians of repeats measured side by side in one process (the machines are shared
and noisy); timing figures of real-time runs are percentiles over every sample of the run.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil_bench import pd_example
from hil_bench.config import RunConfig, apply_values, load_run
from hil_bench.link.protocol import DEFAULT_BAUD
from hil_bench.rundir import SUMMARY_FILE

if TYPE_CHECKING:
    from hil_bench.api import Result
    from hil_bench.vmcu import StepProfile

BAUDS = (115_200, 250_000, 500_000, 1_000_000)
RAM_SIZE = 2048  # ATmega328P SRAM
# The profiled runs: the paper's predictor and the delay-aware one on paper-delay2 (d = 2),
# and the horizon MPC with TDC on push (d = 2; its predictor assumes d).
PROFILES: dict[str, tuple[str, dict[str, Any]]] = {
    "0": ("paper-delay2", {"predict_delay": 0}),
    "2": ("paper-delay2", {"predict_delay": 2}),
    "hmpc+tdc": ("push", {"controller": "hmpc+tdc"}),
}


def _median_rate(fn: Callable[[], int], repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


# --- software in the loop -------------------------------------------------------------


def bench_sil(steps: int = 5000, repeats: int = 5) -> dict[str, Any]:
    """SIL steps/s (plant + C core + recording) of a single run as sim runs it and through
    the sample-by-sample loop, the plant alone, the core alone."""
    from hil_bench.api import run_config, run_sample_by_sample
    from hil_bench.core import Core
    from hil_bench.params import params_for_run
    from hil_bench.plant import Plant

    rate = load_run("paper-delay2").vehicle.sampling.rate_hz
    run = load_run("paper-delay2", duration_s=steps / rate)
    duties = run_config(run).arrays[["duty_l", "duty_r"]].tolist()
    frame = Plant(run).sense()

    def sil() -> int:  # a batch of one lane (hil_bench.lanes), as hil-bench sim runs it
        run_config(run)
        return steps

    def sample_by_sample() -> int:  # the loop of HIL runs with the core in-process
        run_sample_by_sample(run)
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

    fns = {"sil_steps_per_s": sil, "sample_by_sample_steps_per_s": sample_by_sample,
           "plant_steps_per_s": plant, "core_steps_per_s": core}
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
        with VirtualMCU(elf, pacing="lockstep", profile=path) as mcu:
            res = run_config(run, target=mcu.port, pacing="lockstep")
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
    profile of the step by stage with the paper's predictor (predict_delay 0), with the
    delay-aware one (predict_delay 2), and of the horizon MPC (hmpc+tdc on push, d = 2)."""
    out: dict[str, Any] = {"profile": {}}
    for key, (scenario, overrides) in PROFILES.items():
        res, steps, elf = _profiled_run(load_run(scenario, duration_s=duration, **overrides))
        s = res.summary
        cycles = res.arrays["fw_cycles"].astype(float)
        period_cycles = s["firmware"]["f_cpu"] / s["rate_hz"]
        out["profile"][key] = stage_profile(steps, cycles)
        figures = {"cycles_p50": float(np.median(cycles)), "cycles_max": float(cycles.max()),
                   "cycles_share_of_period_max": float(cycles.max()) / period_cycles,
                   "fell": s["fell"]}
        if key != "0":
            out[key] = figures
            continue
        flash, ram = _sizes(elf)
        stack_free = (s["mcu_status"] or {}).get("stack_free")
        out.update(figures, flash_bytes=flash, static_ram_bytes=ram,
                   stack_high_water_bytes=None if stack_free is None
                   else RAM_SIZE - ram - stack_free,
                   lockstep_x_realtime=s["duration_s"] / s["wall_s"])  # the loop, not start-up
    return out


# --- real time ------------------------------------------------------------------------


def at_rate(run: RunConfig, rate_hz: float) -> RunConfig:
    """``run`` at ``rate_hz`` as a scenario written for that rate would give it: the plant's
    substeps scaled so its RK4 step is no longer than the configured one (docs/scenarios.md);
    the controller's gains stay as configured (only the timing is measured here)."""
    s = run.vehicle.sampling
    substeps = max(1, math.ceil(s.substeps * s.rate_hz / rate_hz - 1e-9))
    return apply_values(run, {"sampling.rate_hz": float(rate_hz), "sampling.substeps": substeps},
                        f"{rate_hz:g} Hz")


def _realtime_run(run: RunConfig, baud: int, rerun: bool = False,
                  elf: Path | None = None) -> dict[str, Any]:
    """A real-time run of ``run`` against its firmware (built for its rate and ``baud``; or
    ``elf``) in a virtual MCU: its summary, also when the run stopped early (a dead link)."""
    from hil_bench.api import run_config
    from hil_bench.errors import RunError

    with tempfile.TemporaryDirectory(prefix="hil-bench-rt-") as tmp:
        try:
            return run_config(run, target="vmcu", pacing="realtime", baud=baud,
                              out=Path(tmp) / "run", rerun=rerun, elf=elf).summary
        except RunError as e:  # its summary says why and holds what it measured till then
            path = Path(tmp) / "run" / SUMMARY_FILE
            return json.loads(path.read_text()) if path.exists() else {"error": str(e)}


def _timing(s: dict[str, Any]) -> dict[str, Any]:
    keys = ("deadline_misses", "steps", "fell", "rtt_ms", "rtt_limit_ms", "lateness_us",
            "logging_share", "cpu_s", "wall_s", "fw_cycles", "completed", "error",
            "skipped_periods", "host_stages_us",  # the bench's own time, by stage
            "late_replies",  # whose lateness each miss was (docs/bench.md)
            "vmcu")  # its exit report: how often it fell behind real time
    return {**{k: s.get(k) for k in keys}, "f_cpu": (s.get("firmware") or {}).get("f_cpu")}


def bench_realtime(duration: float = 60.0) -> dict[str, Any]:
    """Lateness, round trip against the computed floor and the loop's share of time spent
    recording, over ``duration`` s of the main job (paper-delay2, 100 Hz, 500,000 baud,
    rerun on). Faster rates: ``bench_rates``."""
    run = load_run("paper-delay2", duration_s=duration)
    return {"at_100hz": _timing(_realtime_run(run, DEFAULT_BAUD, rerun=True))}


RATES = (100.0, 200.0, 500.0, 1000.0)
CEILING_RATES = (2000.0,)  # tried while the rate before kept every deadline
RATE_BAUD = 1_000_000
FAST_BAUD = 2_000_000  # exact at 16 MHz with U2X (UBRR 0): half of 1 Mbaud's wire time


@dataclasses.dataclass(frozen=True)
class RateFirmware:
    """A firmware of the rate sweep: one of our controllers (``mode``) built for each rate,
    or the light example firmware (``mode`` None: firmware/examples/pd_fw.c, a float PD
    whose step is ~0.7 ms), at ``baud``. With a ``scenario`` (one written for its rate, its
    gains designed for it: fast-500, fast-1000) it runs that scenario at its own rate only,
    its controller built for that rate and ``baud``."""

    mode: str | None
    baud: int
    label: str
    scenario: str | None = None


# The firmwares of the rate sweep: the paper's controller; the same at 500 Hz and 1 kHz
# with the gains of those rates (fast-500 at 1 Mbaud, fast-1000 at 2 Mbaud: issue 23's
# goals); the same firmware built with controller "none" (duty 0), whose step is all the
# core then does: the bench's own ceiling, at 1 and 2 Mbaud; and a light firmware of its
# own, as users' balancing loops are.
RATE_FIRMWARES = {
    "mpc+tdc": RateFirmware("mpc+tdc", RATE_BAUD, "the paper's controller (paper-delay2)"),
    "fast-500": RateFirmware("mpc+tdc", RATE_BAUD, "the paper's controller (fast-500)",
                             "fast-500"),
    "fast-1000": RateFirmware("mpc+tdc", FAST_BAUD, "the paper's controller (fast-1000)",
                              "fast-1000"),
    "none": RateFirmware("none", RATE_BAUD, "controller none (paper-delay2, --controller none)"),
    "none-2M": RateFirmware("none", FAST_BAUD, "controller none at 2 Mbaud"),
    "pd": RateFirmware(None, RATE_BAUD, "light firmware (firmware/examples/pd_fw.c)"),
}


def cannot_answer(first: dict[str, Any] | None, rate_hz: float) -> str | None:
    """Why no reply can come in time at ``rate_hz``, by the first rate's run of the same
    firmware, or None: the round trip's floor (wire time plus the median control step) is
    not shorter than the period."""
    if not first or first.get("rtt_limit_ms") is None or not first.get("f_cpu"):
        return None
    period_ms, floor_ms = 1e3 / rate_hz, first["rtt_limit_ms"]
    if floor_ms < period_ms:
        return None
    step_ms = 1e3 * first["fw_cycles"]["p50"] / first["f_cpu"]
    return (f"no reply can be in time: the {period_ms:.2f} ms period is not longer than the "
            f"round trip's floor {floor_ms:.2f} ms (control step {step_ms:.2f} ms + wire)")


def rate_sweep(run: RunConfig, duration: float, rates: tuple[float, ...] = RATES,
               more: tuple[float, ...] = CEILING_RATES, baud: int = RATE_BAUD,
               elf_for: Callable[[float], Path] | None = None) -> dict[str, Any]:
    """Real-time runs of ``run`` for ``duration`` s at each of ``rates`` (then ``more``,
    while the last rate kept every deadline), the firmware built for each rate and ``baud``
    (or ``elf_for(rate)``'s). A rate whose period is not longer than the floor measured at
    the first rate is skipped (no reply could come in time). ``ceiling_hz``: the highest
    rate without a miss."""
    from hil_bench.runner import stop

    out: dict[str, Any] = {"by_rate": {}}
    first = None  # the first rate's figures: its floor tells which rates cannot work
    for rate in (*rates, *more):
        if stop.requested():
            break
        last = list(out["by_rate"].values())[-1:]
        if rate in more and not (last and last[0].get("deadline_misses") == 0):
            break  # a faster rate only while the last one kept every deadline
        why = cannot_answer(first, rate)
        if why:
            out["by_rate"][f"{rate:g}"] = {"skipped": why, "period_ms": 1e3 / rate}
            continue
        timed = dataclasses.replace(run.scenario, duration_s=duration)
        elf = None if elf_for is None else elf_for(rate)
        r = _timing(_realtime_run(at_rate(dataclasses.replace(run, scenario=timed), rate),
                                  baud, elf=elf))
        out["by_rate"][f"{rate:g}"] = {**r, "period_ms": 1e3 / rate}
        first = first or r
    ok = [float(k) for k, v in out["by_rate"].items()
          if v.get("deadline_misses") == 0 and v.get("completed")]
    out["ceiling_hz"] = max(ok) if ok else None
    return out


def _firmware_sweep(fw: RateFirmware, duration: float, rates: tuple[float, ...],
                    more: tuple[float, ...], tmp: Path) -> dict[str, Any]:
    """``rate_sweep`` of one of RATE_FIRMWARES: paper-delay2 at ``rates`` (then ``more``),
    or its scenario at the one rate it is written for."""
    if fw.scenario is not None:
        run = load_run(fw.scenario, controller=fw.mode)
        return rate_sweep(run, duration, (run.vehicle.sampling.rate_hz,), (), fw.baud)
    elf_for = None
    if fw.mode is None:
        elf_for = functools.partial(pd_example.build, tmp, fw.baud)
    return rate_sweep(load_run("paper-delay2", controller=fw.mode or "none"), duration,
                      rates, more, fw.baud, elf_for)


def bench_rates(duration: float = 60.0, rates: tuple[float, ...] = RATES,
                more: tuple[float, ...] = CEILING_RATES) -> dict[str, Any]:
    """The rate sweep (``rate_sweep``) for each of RATE_FIRMWARES: deadline misses, round
    trip against its floor, lateness and the bench's time by stage, at each rate (a fast
    scenario's: at its own); the highest rate without a miss. With controller none the
    vehicle falls (at about 1.3 s): the plant then lies still and the run goes on to its
    end, the bench's work per step unchanged (docs/bench.md)."""
    from hil_bench.runner import stop

    out: dict[str, Any] = {"duration_s": duration, "firmwares": {}}
    with tempfile.TemporaryDirectory(prefix="hil-bench-fw-") as tmp:
        for key, fw in RATE_FIRMWARES.items():
            if stop.requested():
                break
            out["firmwares"][key] = {"label": fw.label, "baud": fw.baud,
                                     **_firmware_sweep(fw, duration, rates, more, Path(tmp))}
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


def bench_sweep(duration: float = 10.0, seeds: int = 256, repeats: int = 2) -> dict[str, Any]:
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
    rate = load_run("paper-delay2").vehicle.sampling.rate_hz
    return {"points": 8 * seeds, "steps_per_point": int(round(duration * rate)),
            "one_worker": med[1], "two_workers": med[2],
            "scaling": med[2]["points_per_s"] / med[1]["points_per_s"]}


def bench_lanes(duration: float = 10.0, points: int = 128, single: int = 16,
                repeats: int = 3) -> dict[str, Any]:
    """One core: paper-delay2 points (mpc and mpc+tdc, delays 0-3, a seed each) as lanes
    (hil_bench.lanes, all ``points`` at once) beside the per-point engine (``single`` of
    them, each through the sample-by-sample loop, as sweeps ran them before lanes),
    alternately ``repeats`` times: plant steps/s of each, their ratio, and the lanes'
    seconds per stage and step (from a timed pass that steps a sample at a time)."""
    from hil_bench.api import run_sample_by_sample
    from hil_bench.lanes import run_lanes

    cfgs = [load_run("paper-delay2", duration_s=duration, controller=("mpc", "mpc+tdc")[i % 2],
                     delay=i // 2 % 4, seed=i) for i in range(points)]
    steps = cfgs[0].steps
    run_lanes(cfgs[:2]), run_lanes(cfgs[:2], {}), run_sample_by_sample(cfgs[0])  # warm
    lanes, per_point, times = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run_lanes(cfgs)
        lanes.append(points * steps / (time.perf_counter() - t0))
        t: dict[str, float] = {}
        run_lanes(cfgs, t)  # stage by stage, a sample at a time: where the time goes
        times.append(t)
        t0 = time.perf_counter()
        for c in cfgs[:single]:
            run_sample_by_sample(c)
        per_point.append(single * steps / (time.perf_counter() - t0))
    lane_steps = points * steps
    stages = {k: statistics.median(t[k] for t in times) / lane_steps * 1e6 for k in times[0]}
    return {"points": points, "steps_per_point": steps,
            "lanes_steps_per_s": statistics.median(lanes),
            "per_point_steps_per_s": statistics.median(per_point),
            "ratio": statistics.median(a / b for a, b in zip(lanes, per_point, strict=True)),
            "stage_us_per_step": stages}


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
            res = run_config(run, target="vmcu", pacing="realtime", out=Path(tmp) / "run")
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
