"""Resuming a sweep: of its points, compute only those without a row in the results yet.
The one loop behind ``hil-bench sweep`` and the scripts' sweeps (scripts/fault_table.py,
scripts/robustness.py), which resume by being run again."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil_bench.records import ARRAYS_FILE
from hil_bench.sweep.engine import Progress, compute
from hil_bench.sweep.results import RESULTS_FILE, ResultStore
from hil_bench.sweep.spec import Point


def pending(points: list[Point], done: set[str], record: Path | None = None) -> list[Point]:
    """The points to compute, each id once: those not in ``done`` and, with ``record``,
    those whose run directory under it lacks its arrays (a run kept for later reading)."""
    return list({p.point_id: p for p in points if p.point_id not in done or (
        record is not None and not (record / p.point_id / ARRAYS_FILE).exists())}.values())


def resumed(points: list[Point], target: str, out: Path, *, workers: int,
            record: Path | None = None) -> dict[str, dict[str, Any]]:
    """Every row of OUT/results.parquet by its point id (the points' and those of earlier
    calls), after computing on a local cluster of ``workers`` the points it lacks (see
    ``pending``)."""
    out.mkdir(parents=True, exist_ok=True)
    store = ResultStore(out / RESULTS_FILE)
    todo = pending(points, store.point_ids(), record)
    keys = (*points[0].values, "seed") if points else ()
    compute(todo, target, store, Progress(len(todo), keys), workers=workers, record=record)
    rows = [] if store.table is None else store.table.to_pylist()
    return {r["point_id"]: r for r in rows}
