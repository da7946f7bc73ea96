"""Batched SIL lanes (hil_bench.lanes) against single runs: the same bits, row by row.

Three ways to run a configuration must agree: a lane among others (run_lanes), the single
run `hil-bench sim` makes (run_config: a batch of one, its rows written into the run
directory's file as they come), and the sample-by-sample loop of HIL runs with the core
in-process (run_sample_by_sample), which shares no loop code with lanes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from waits import wait_for_rows

from hil_bench.api import run_config, run_sample_by_sample
from hil_bench.config import RunConfig, apply_values, load_run
from hil_bench.lanes import run_lanes
from hil_bench.records import load_arrays

# A grid that mixes what changes a run's path through the code: controllers, delays,
# the predictor, mismatch, lean and push, both estimators and current sources, both motor
# kinds, seeds, and a lane that falls (no control).
GRID: list[tuple[str, dict[str, Any]]] = [
    ("paper-delay2", {"controller.mode": "mpc+tdc"}),
    ("paper-delay2", {"controller.mode": "mpc", "delay": 0}),
    ("paper-delay2", {"controller.mode": "hmpc+tdc", "delay": 3}),
    ("paper-delay2", {"controller.mode": "none"}),
    ("paper-nodelay", {"seed": 11}),
    ("mismatch", {}),
    ("lean-step", {"controller_settings.estimator.kind": "kinematic"}),
    ("push", {"controller_settings.lower.current": "observed"}),
    ("hard-push", {"vehicle.motor.type": "pm"}),
    ("hard-push", {"controller.mode": "mpc+tdc", "seed": 5}),
]
# Scenario events of every fault kind, pushes, a link event (skipped in SIL) and
# expectations, a few to a lane
FAULTS = {"gyro_bias": {"value_dps": 2.0}, "gyro_noise": {"std_dps": 5.0},
          "gyro_saturation": {"full_scale_dps": 20.0}, "gyro_stuck": {},
          "accel_saturation": {"full_scale_g": 0.5}, "accel_stuck": {},
          "encoder_dropout": {"side": "right"}, "encoder_miscount": {"loss": 0.3},
          "motor_weak": {"factor": 0.6, "side": "left"}, "motor_dead": {"side": "left"},
          "battery_sag": {"v_bat": 30.0}, "current_limit": {"i_max": 20.0}}
EVENT_LANES = [list(FAULTS)[i::4] for i in range(4)]


def _events(kinds: list[str]) -> list[dict[str, Any]]:
    """A push at 0.5 s, then each fault for 0.4 s, overlapping the next, the last to the end."""
    out: list[dict[str, Any]] = [{"t": 0.5, "push": {"force_n": 200.0, "duration_s": 0.1}}]
    for i, kind in enumerate(kinds):
        last = i == len(kinds) - 1
        out.append({"t": 0.8 + 0.3 * i, "fault": {"kind": kind, **FAULTS[kind],
                                                   **({} if last else {"duration_s": 0.4})}})
    return out


def _cfg(name: str, values: dict[str, Any]) -> RunConfig:
    return apply_values(load_run(name, duration_s=3.0), values, "test grid")


def _single(cfg: RunConfig, out: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """The run `hil-bench sim` makes, read back from its directory; and it is the
    sample-by-sample loop's run to the bit."""
    summary = run_config(cfg, out=out, rerun=False).summary
    summary.pop("recording")
    arrays = load_arrays(out)
    ref = run_sample_by_sample(cfg)
    assert not _same_bits(arrays, ref.arrays), _same_bits(arrays, ref.arrays)
    assert summary == ref.summary
    return arrays, summary


def _same_bits(a: np.ndarray, b: np.ndarray) -> list[str]:
    """The columns whose bytes differ."""
    return [n for n in a.dtype.names if a[n].tobytes() != b[n].tobytes()]


def test_every_lane_of_a_mixed_batch_is_its_single_run_to_the_bit(tmp_path: Path) -> None:
    cfgs = [_cfg(name, values) for name, values in GRID]
    lanes = run_lanes(cfgs)
    fell = 0
    for i, (cfg, lane) in enumerate(zip(cfgs, lanes, strict=True)):
        arrays, summary = _single(cfg, tmp_path / f"run{i}")
        assert not _same_bits(arrays, lane.arrays), (GRID[i], _same_bits(arrays, lane.arrays))
        assert lane.summary == summary, GRID[i]
        fell += summary["fell"]
    assert fell == 1  # the uncontrolled lane falls, and only it: the grid is what it says


def test_a_lane_does_not_depend_on_its_neighbours() -> None:
    cfgs = [_cfg(name, values) for name, values in GRID[:4]]
    alone = run_lanes(cfgs[2:3])[0]
    together = run_lanes(cfgs)[2]
    assert not _same_bits(alone.arrays, together.arrays)


def test_lanes_timed_stage_by_stage_are_the_same_bits() -> None:
    """The benchmark's timed path steps a sample at a time, each stage on its own; the
    other runs spans of samples in one kernel call."""
    cfgs = [_cfg(name, values) for name, values in GRID[:3]]
    times: dict[str, float] = {}
    for timed, spans in zip(run_lanes(cfgs, times), run_lanes(cfgs), strict=True):
        assert not _same_bits(timed.arrays, spans.arrays)
    assert times["plant"] > 0 and times["controllers"] > 0


def test_lanes_with_scenario_events_are_their_single_runs_to_the_bit(tmp_path: Path) -> None:
    cfgs = [load_run("scripted", duration_s=3.0)] + [
        load_run("paper-delay2", duration_s=3.0, seed=i, events=_events(kinds))
        for i, kinds in enumerate(EVENT_LANES)]
    lanes = run_lanes(cfgs)
    for i, (cfg, lane) in enumerate(zip(cfgs, lanes, strict=True)):
        arrays, summary = _single(cfg, tmp_path / f"run{i}")
        assert not _same_bits(arrays, lane.arrays), (i, _same_bits(arrays, lane.arrays))
        assert lane.summary == summary, i
        assert np.count_nonzero(arrays["active_faults"]) > 0
    assert "expectations" in lanes[0].summary  # scripted's [expect], evaluated


def test_lanes_of_one_batch_share_their_length_and_rate() -> None:
    with pytest.raises(ValueError, match="rate and their number of steps"):
        run_lanes([load_run("paper-delay2", duration_s=1.0), load_run("paper-delay2")])


def test_a_lane_longer_than_one_block_of_sensor_noise_is_its_single_run(tmp_path: Path) -> None:
    """Sensors draws its normals 3 x 4096 at a time; lanes draw theirs a block of samples
    at a time too, all lanes' blocks at once."""
    cfg = load_run("paper-delay2", duration_s=45.0)  # 4,500 samples
    lane = run_lanes([cfg])[0]
    arrays, summary = _single(cfg, tmp_path / "run")
    assert not _same_bits(arrays, lane.arrays) and lane.summary == summary


def test_a_killed_sim_keeps_every_row_it_made(tmp_path: Path, root: Path) -> None:
    """A batch of one writes its rows in place into the run's memory-mapped file: SIGKILL,
    no clean-up at all, still leaves every finished row, and they are the run's bits."""
    out = tmp_path / "r"
    # 2,000,000 samples: seconds at lanes' speed, so that the kill comes while it runs
    proc = subprocess.Popen([sys.executable, "-m", "hil_bench", "sim", "--duration", "20000",
                             "--out", str(out)], cwd=root, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        wait_for_rows(out, 2000, proc)  # past the file's first chunk
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == -signal.SIGKILL  # killed mid-run, not finished before it
    kept = load_arrays(out)
    assert len(kept) >= 2000 and list(kept["k"]) == list(range(len(kept)))
    ref = run_sample_by_sample(load_run("paper-delay2", duration_s=len(kept) / 100.0))
    assert not _same_bits(kept, ref.arrays)
