"""A sweep's spec (TOML): the base scenario, the target, the seeds and the grid, checked
before any work; its points, each a resolved configuration with a stable id."""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil_bench.config import ConfigError, RunConfig, apply_values, load_run, read_toml, section_of
from hil_bench.errors import UserError
from hil_bench.firmware import foreign_elf

TARGETS = ("sil", "vmcu")
SWEEP_KEYS = {"scenario", "target", "duration_s", "seeds", "elf"}
MAX_POINTS = 1_000_000


@dataclass(frozen=True)
class Point:
    """One run of the sweep: the grid's values, the seed, the resolved configuration."""

    point_id: str
    values: dict[str, Any]
    seed: int
    cfg: RunConfig
    elf: Path | None = None  # foreign firmware in the virtual MCU (None: ours)


@dataclass(frozen=True)
class Spec:
    path: Path
    scenario: str
    target: str
    duration_s: float | None
    seeds: tuple[int, ...]
    grid: dict[str, list[Any]]
    elf: Path | None = None  # foreign firmware for every point (hil_bench.firmware)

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
    elf = _elf(path, sweep)
    spec = Spec(path, _scenario(path, sweep), _target(path, sweep, elf),
                _duration(path, sweep), _seeds(path, sweep), _grid(path, grid), elf)
    if spec.size > MAX_POINTS:
        raise UserError(f"{path}: {spec.size:,} points: more than {MAX_POINTS:,}")
    return spec


def _scenario(path: Path, sweep: dict[str, Any]) -> str:
    sc = sweep.get("scenario", "paper-delay2")
    if not isinstance(sc, str):
        raise UserError(f"{path}: key 'sweep.scenario' must be a scenario name or path")
    return sc


def _target(path: Path, sweep: dict[str, Any], elf: Path | None) -> str:
    target = sweep.get("target", "sil" if elf is None else "vmcu")
    if target not in TARGETS:
        raise UserError(f"{path}: key 'sweep.target' = {target!r}: must be sil or vmcu")
    if elf is not None and target != "vmcu":
        raise UserError(f"{path}: key 'sweep.elf': a firmware ELF runs in the virtual MCU: "
                        f"sweep.target must be \"vmcu\", not {target!r}")
    return target


def _elf(path: Path, sweep: dict[str, Any]) -> Path | None:
    """sweep.elf, relative to the spec's own directory, checked as ``run --elf``'s."""
    elf = sweep.get("elf")
    if elf is None:
        return None
    if not isinstance(elf, str) or not elf:
        raise UserError(f"{path}: key 'sweep.elf' must be the path of a firmware ELF")
    return foreign_elf(path.parent / elf, f"{path}: key 'sweep.elf' =").elf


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
        _check_distinct(path, key, values)
    _check_targets(path, grid)
    return dict(grid)


def _check_distinct(path: Path, key: str, values: list[Any]) -> None:
    """A value given twice would be two rows of one point (the same point_id)."""
    seen: set[tuple[type | str, Any]] = set()
    for v in values:
        if (_kind(v), v) in seen:
            raise UserError(f"{path}: key 'grid.{key}' repeats the value {v!r}: give each "
                            "value once")
        seen.add((_kind(v), v))


def _kind(v: Any) -> type | str:
    """1 and 1.0 are one number; True is not 1."""
    return "number" if isinstance(v, int | float) and not isinstance(v, bool) else type(v)


def _check_targets(path: Path, grid: dict[str, Any]) -> None:
    """Two keys naming one value (``controller`` and ``controller.mode``, ``body.M`` and
    ``vehicle.body.M``, ``events.1.x`` and ``events.01.x``) would set it twice, the last
    one winning while the row shows both: refused."""
    seen: dict[tuple[str, str], str] = {}
    for key in grid:
        try:
            section, dotted = section_of(key)
        except ConfigError as e:
            raise UserError(f"{path} [grid]: {e}") from None
        target = (section, ".".join(str(int(p)) if p.isdigit() else p
                                    for p in dotted.split(".")))
        if target in seen:
            raise UserError(f"{path}: keys 'grid.{seen[target]}' and 'grid.{key}' set the "
                            f"same value ({section} {target[1]}): give one of them")
        seen[target] = key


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
        out += seeded(cfg, values, spec.seeds, spec.target, spec.elf)
    return out


def seeded(cfg: RunConfig, values: dict[str, Any], seeds: Iterable[int], target: str,
           elf: Path | None = None) -> list[Point]:
    """``cfg`` once per seed, each a point with its id: every sweep's points are built here
    (a spec's grid, push-limit's impulses, the scripts' cases); ``elf``: foreign firmware."""
    out = []
    shared = _id_data(cfg, target, elf)  # the seeds differ in the scenario only
    for seed in seeds:
        c = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, seed=seed))
        out.append(Point(_hash_id(c, shared), values, seed, c, elf))
    return out


def _check_runnable(cfg: RunConfig, spec: Spec, values: dict[str, Any]) -> None:
    """What a single run checks beyond the config files (here: at least one sample)."""
    from hil_bench.api import check_steps

    try:
        check_steps(cfg)
    except UserError as e:
        raise UserError(f"{spec.path}: the point {values}: {e}") from None


def point_id(cfg: RunConfig, target: str, elf: Path | None = None) -> str:
    """A stable hash of the resolved configuration (seed included), the target and, for
    foreign firmware, its ELF's bytes (a rebuilt ELF is another point)."""
    return _hash_id(cfg, _id_data(cfg, target, elf))


def _id_data(cfg: RunConfig, target: str, elf: Path | None) -> dict[str, str]:
    """What a point's id hashes besides its scenario, each as its JSON text (the same for
    all seeds of a configuration: converted once, it was 80 % of a point's build time)."""
    data: dict[str, Any] = {"target": target, "vehicle": dataclasses.asdict(cfg.vehicle),
                            "controller": dataclasses.asdict(cfg.controller)}
    if elf is not None:
        data["elf"] = hashlib.sha256(elf.read_bytes()).hexdigest()
    return {k: json.dumps(v, sort_keys=True, default=str) for k, v in data.items()}


def _hash_id(cfg: RunConfig, shared: dict[str, str]) -> str:
    """The hash of json.dumps(all of it, sort_keys=True), its text put together from the
    pieces (the same text, so the same ids as every earlier sweep's)."""
    pieces = {**shared, "scenario": json.dumps(dataclasses.asdict(cfg.scenario),
                                               sort_keys=True, default=str)}
    text = "{" + ", ".join(f"{json.dumps(k)}: {pieces[k]}" for k in sorted(pieces)) + "}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]
