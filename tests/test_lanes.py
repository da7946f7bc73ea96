"""Batched SIL lanes (hil_bench.lanes) against single runs: the same bits, row by row."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil_bench.api import run_config
from hil_bench.config import RunConfig, apply_values, load_run
from hil_bench.lanes import run_lanes, supported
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


def _cfg(name: str, values: dict[str, Any]) -> RunConfig:
    return apply_values(load_run(name, duration_s=3.0), values, "test grid")


def _single(cfg: RunConfig, out: Path) -> tuple[np.ndarray, dict[str, Any]]:
    summary = run_config(cfg, out=out, rerun=False).summary
    summary.pop("recording")
    return load_arrays(out), summary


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


def test_lanes_refuse_what_they_do_not_run() -> None:
    scripted = load_run("scripted")
    assert not supported(scripted)
    with pytest.raises(ValueError, match="scenario events"):
        run_lanes([scripted])
    with pytest.raises(ValueError, match="rate and their number of steps"):
        run_lanes([load_run("paper-delay2", duration_s=1.0), load_run("paper-delay2")])


def test_a_lane_longer_than_one_block_of_sensor_noise_is_its_single_run(tmp_path: Path) -> None:
    """Sensors draws its normals 3 x 4096 at a time; a lane draws all of its own at once."""
    cfg = load_run("paper-delay2", duration_s=45.0)  # 4,500 samples
    lane = run_lanes([cfg])[0]
    arrays, summary = _single(cfg, tmp_path / "run")
    assert not _same_bits(arrays, lane.arrays) and lane.summary == summary
