"""Each deadline miss of a real-time run is laid at someone's door in the summary's timing
block (``late_replies``: mcu, host, vmcu, link; docs/bench.md, "What the numbers mean"):
the real firmware in the virtual MCU, the bench's own loop, a real pty, and in each test
one party made late on purpose. Counts are checked as lower bounds where a loaded machine
may add misses of its own.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil_bench.api import run_config
from hil_bench.config import load_run
from hil_bench.link import FaultConfig
from hil_bench.runner.stages import STAGES

CAUSES = ("mcu", "host", "vmcu", "link")


@pytest.fixture(autouse=True)
def _toolchain() -> None:
    if shutil.which("avr-gcc") is None:
        pytest.skip("avr-gcc not installed")


def _late(s: dict[str, Any]) -> dict[str, int]:
    """The summary's attribution, checked whole: one cause for every miss."""
    late = s["late_replies"]
    assert set(late) == set(CAUSES)
    assert sum(late.values()) == s["deadline_misses"] + s["link_event_misses"], s
    assert len(s["late_replies_first"]) == min(20, sum(late.values()))
    print(f"\nmisses {s['deadline_misses']}: {late}; first {s['late_replies_first'][:8]}")
    return late


class _Stall:
    """The bench's thread stalled: every ``every``-th write (a SENSOR) returns ``stall_s``
    late, as when the host descheduled the bench in the middle of its step."""

    def __init__(self, inner: Any, every: int, stall_s: float) -> None:
        self.inner, self.every, self.stall_s = inner, every, stall_s
        self.writes = self.stalls = 0

    def write(self, data: bytes) -> int:
        n = self.inner.write(data)
        self.writes += 1
        if self.writes % self.every == 0:
            self.stalls += 1
            time.sleep(self.stall_s)  # the fault itself, not a wait for a state
        return n

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def test_a_stalled_bench_is_host_late() -> None:
    """30 ms stalls of the bench right after sending SENSOR: the answer is there when the
    bench comes back past the deadline (host), and the next steps begin too late (host)."""
    held: dict[str, _Stall] = {}

    def wrap(t: Any) -> _Stall:
        held["t"] = _Stall(t, every=80, stall_s=0.03)
        return held["t"]

    s = run_config(load_run("paper-delay2", duration_s=3.0), target="vmcu", rerun=False,
                   wrap_transport=wrap).summary
    late = _late(s)
    assert held["t"].stalls >= 3
    assert late["host"] >= held["t"].stalls  # each stall: its own sample at least
    assert late["mcu"] == 0  # the paper's step fits 10 ms by far


def test_a_stall_longer_than_periods_skips_them() -> None:
    """A 50 ms stall of the bench at 100 Hz: the periods that end while it stalls are
    skipped (no SENSOR, the held command, the plant on in wall-clock time), counted, and
    laid at the host's door; the steps after it start within their period again, with no
    catch-up burst (each step of today's bench lagged the stall for many periods)."""
    held: dict[str, _Stall] = {}

    def wrap(t: Any) -> _Stall:
        held["t"] = _Stall(t, every=80, stall_s=0.05)
        return held["t"]

    res = run_config(load_run("paper-delay2", duration_s=3.0), target="vmcu", rerun=False,
                     wrap_transport=wrap)
    s, arr = res.summary, res.arrays
    late = _late(s)
    stalls = held["t"].stalls
    assert stalls >= 3 and len(arr) == s["steps"] == 300  # every period has its row
    assert s["skipped_periods"] >= 3 * stalls  # 50 ms: its own sample, then >= 3 passed
    assert late["host"] >= s["skipped_periods"] + stalls
    skipped = arr["lateness_us"] >= 1e4
    assert np.count_nonzero(skipped) == s["skipped_periods"]
    assert np.all(arr["missed"][skipped] == 1)
    assert np.all(np.isnan(arr["rtt_ms"][skipped]))
    # one SENSOR per step that was not skipped (the handshake's and STOP's frames aside)
    sensors = s["steps"] - s["skipped_periods"]
    assert held["t"].writes >= sensors and held["t"].writes <= sensors + 8, held["t"].writes
    # where the steps' time went: every stage measured; the stall is in the SENSOR's write
    stages = s["host_stages_us"]
    assert list(stages) == list(STAGES)
    assert all(0 <= v["p50"] <= v["p99"] <= v["max"] for v in stages.values()), stages
    assert stages["write"]["max"] >= 5e4 > stages["write"]["p50"]


def test_delayed_frames_are_link_late(tmp_path: Path) -> None:
    """The link holds 3 % of the SENSORs 30 ms: the bench and the MCU are on time, the
    frames are not (link)."""
    s = run_config(load_run("paper-delay2", duration_s=3.0), target="vmcu", rerun=False,
                   faults=FaultConfig.parse("delay=0.03:30,dir=tx,seed=5")).summary
    late, delayed = _late(s), s["faults"]["faults_tx"]["delayed"]
    assert delayed > 0 and late["mcu"] == 0
    # every delayed SENSOR misses; a stall of this machine may claim one for host or vmcu
    assert late["link"] >= delayed - late["host"] - late["vmcu"] > 0


def test_a_step_longer_than_the_period_is_mcu_late() -> None:
    """fast-500 (2 ms) with the horizon MPC and TDC, whose step takes ~64,000 cycles (4 ms
    at 16 MHz, docs/firmware.md): every sample misses, each the MCU's."""
    cfg = load_run("fast-500", duration_s=1.0, controller="hmpc+tdc")
    s = run_config(cfg, target="vmcu", rerun=False).summary
    late = _late(s)
    assert s["deadline_misses"] >= 0.9 * s["steps"]
    assert late["mcu"] == s["deadline_misses"]


def _child(name: str) -> int:
    """The pid of this process's child called ``name`` (the run's hil-vmcu)."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        comm, rest = stat[stat.index("(") + 1 : stat.rindex(")")], stat[stat.rindex(")") + 2 :]
        if comm == name and int(rest.split()[1]) == os.getpid():
            return int(pid)
    raise AssertionError(f"no child process {name}")


class _FreezeMcu:
    """Every ``every``-th SENSOR, the virtual MCU is stopped (SIGSTOP) for ``freeze_s``:
    the emulator falls behind real time as on a machine too busy to run it."""

    def __init__(self, inner: Any, every: int, freeze_s: float) -> None:
        self.inner, self.every, self.freeze_s = inner, every, freeze_s
        self.pid = _child("hil-vmcu")
        self.writes = self.freezes = 0
        self.timers: list[threading.Timer] = []

    def write(self, data: bytes) -> int:
        self.writes += 1
        if self.writes % self.every == 0:
            os.kill(self.pid, signal.SIGSTOP)
            timer = threading.Timer(self.freeze_s, self.thaw)
            timer.start()
            self.timers.append(timer)
            self.freezes += 1
        return self.inner.write(data)

    def thaw(self) -> None:
        with contextlib.suppress(ProcessLookupError):  # the run may have ended it
            os.kill(self.pid, signal.SIGCONT)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def test_a_virtual_mcu_behind_real_time_is_vmcu_late() -> None:
    """The virtual MCU frozen for 40 ms now and then: its answers come late with a normal
    step (not mcu), the bench waited on time (not host), and the virtual MCU said at once
    that it fell behind (vmcu; before, it said so only past 250 ms)."""
    held: dict[str, _FreezeMcu] = {}

    def wrap(t: Any) -> _FreezeMcu:
        held["t"] = _FreezeMcu(t, every=80, freeze_s=0.04)
        return held["t"]

    try:
        s = run_config(load_run("paper-delay2", duration_s=3.0), target="vmcu",
                       rerun=False, wrap_transport=wrap).summary
    finally:
        for timer in held["t"].timers if "t" in held else []:
            timer.join()
    late = _late(s)
    assert held["t"].freezes >= 3
    assert late["vmcu"] >= held["t"].freezes and late["mcu"] == 0
