"""A sweep's spec (TOML): the base scenario, the target, the seeds and the grid, checked
before any work; its points, each a resolved configuration with a stable id."""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil_bench.config import ConfigError, RunConfig, apply_values, load_run, read_toml
from hil_bench.errors import UserError

TARGETS = ("sil", "vmcu")
SWEEP_KEYS = {"scenario", "target", "duration_s", "seeds"}
MAX_POINTS = 1_000_000


@dataclass(frozen=True)
class Point:
    """One run of the sweep: the grid's values, the seed, the resolved configuration."""

    point_id: str
    values: dict[str, Any]
    seed: int
    cfg: RunConfig


@dataclass(frozen=True)
class Spec:
    path: Path
    scenario: str
    target: str
    duration_s: float | None
    seeds: tuple[int, ...]
    grid: dict[str, list[Any]]

    @property
    def size(self) -> int:
        return len(self.seeds) * math.prod(len(v) for v in self.grid.values())


def load_spec(path: Path) -> Spec:
    """The spec at ``path``; a bad one is a UserError (exit 2) naming the key."""
    raw = read_toml(path)  # a regular file only, as every config file
    for key in raw:
        if key not in ("sweep", "grid"):
            raise UserError(f"{path}: unknown table [{key}] (a spec has [sweep] and [grid])")
    sweep, grid = raw.get("sweep", {}), raw.get("grid", {})
    if not isinstance(sweep, dict) or not isinstance(grid, dict):
        raise UserError(f"{path}: [sweep] and [grid] must be tables")
    for key in sweep:
        if key not in SWEEP_KEYS:
            raise UserError(f"{path}: unknown key 'sweep.{key}' (allowed: "
                            f"{', '.join(sorted(SWEEP_KEYS))})")
    spec = Spec(path, _scenario(path, sweep), _target(path, sweep), _duration(path, sweep),
                _seeds(path, sweep), _grid(path, grid))
    if spec.size > MAX_POINTS:
        raise UserError(f"{path}: {spec.size:,} points: more than {MAX_POINTS:,}")
    return spec


def _scenario(path: Path, sweep: dict[str, Any]) -> str:
    sc = sweep.get("scenario", "paper-delay2")
    if not isinstance(sc, str):
        raise UserError(f"{path}: key 'sweep.scenario' must be a scenario name or path")
    return sc


def _target(path: Path, sweep: dict[str, Any]) -> str:
    target = sweep.get("target", "sil")
    if target not in TARGETS:
        raise UserError(f"{path}: key 'sweep.target' = {target!r}: must be sil or vmcu")
    return target


def _duration(path: Path, sweep: dict[str, Any]) -> float | None:
    d = sweep.get("duration_s")
    if d is not None and (isinstance(d, bool) or not isinstance(d, int | float)
                          or not 0 < d <= 1e6):
        raise UserError(f"{path}: key 'sweep.duration_s' = {d!r}: must be a number of "
                        "seconds in (0, 1e6]")
    return None if d is None else float(d)


def _seeds(path: Path, sweep: dict[str, Any]) -> tuple[int, ...]:
    seeds = sweep.get("seeds", 1)
    if isinstance(seeds, int) and not isinstance(seeds, bool) and seeds >= 1:
        return tuple(range(1, seeds + 1))
    ok = (isinstance(seeds, list) and seeds and all(
        isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**32 for s in seeds))
    if not ok or len(set(seeds)) != len(seeds):
        raise UserError(f"{path}: key 'sweep.seeds' = {seeds!r}: must be a count >= 1 or a "
                        "list of distinct seeds in [0, 2^32)")
    return tuple(seeds)


def _grid(path: Path, grid: dict[str, Any]) -> dict[str, list[Any]]:
    if not grid:
        raise UserError(f"{path}: the grid is empty: give [grid] at least one key and values")
    for key, values in grid.items():
        if key in ("seed", "duration_s"):
            raise UserError(f"{path}: key 'grid.{key}': set it in [sweep], not in the grid")
        if not isinstance(values, list) or not values:
            raise UserError(f"{path}: key 'grid.{key}' must be a non-empty list of values")
        if any(isinstance(v, dict | list) for v in values):
            raise UserError(f"{path}: key 'grid.{key}': values must be scalars")
    return dict(grid)


def points(spec: Spec) -> list[Point]:
    """Every combination of the grid, for every seed, resolved and checked as a single run's
    configuration would be (the first bad one is a UserError naming its key)."""
    try:
        base = load_run(spec.scenario, duration_s=spec.duration_s)
    except ConfigError as e:
        raise UserError(f"{spec.path}: sweep.scenario: {e}") from None
    keys = list(spec.grid)
    out = []
    for combo in itertools.product(*(spec.grid[k] for k in keys)):
        values = dict(zip(keys, combo, strict=True))
        cfg = apply_values(base, values, f"{spec.path} [grid]")
        _check_runnable(cfg, spec, values)
        for seed in spec.seeds:
            c = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, seed=seed))
            out.append(Point(point_id(c, spec.target), values, seed, c))
    return out


def _check_runnable(cfg: RunConfig, spec: Spec, values: dict[str, Any]) -> None:
    """What a single run checks beyond the config files (here: at least one sample)."""
    from hil_bench.api import check_steps

    try:
        check_steps(cfg)
    except UserError as e:
        raise UserError(f"{spec.path}: the point {values}: {e}") from None


def point_id(cfg: RunConfig, target: str) -> str:
    """A stable hash of the resolved configuration (seed included) and the target."""
    data = {"target": target, "scenario": dataclasses.asdict(cfg.scenario),
            "vehicle": dataclasses.asdict(cfg.vehicle),
            "controller": dataclasses.asdict(cfg.controller)}
    text = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
