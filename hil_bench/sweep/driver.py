"""``hil-bench sweep``'s work: check the spec and the output directory, skip the points
already in its results (resume), run the rest on Dask, write the sweep's summary."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from hil_bench.errors import UserError
from hil_bench.records import write_json
from hil_bench.rundir import RUNS_DIR, write_text
from hil_bench.runner import stop
from hil_bench.runner.stop import StopSignals
from hil_bench.sweep.engine import Progress, compute
from hil_bench.sweep.results import JOURNAL_DIR, RESULTS_FILE, ResultStore
from hil_bench.sweep.resume import pending
from hil_bench.sweep.spec import Spec, load_spec, points

SWEEP_FILES = {RESULTS_FILE, "summary.json", "spec.toml", "points", JOURNAL_DIR}


def sweep_dir(spec: Spec, out: Path | None, resume: bool) -> Path:
    """DIR (default runs/sweep-<spec name>): new, or a sweep directory of the same spec."""
    d = out if out is not None else RUNS_DIR / f"sweep-{spec.path.stem}"
    if d.exists() and not d.is_dir():
        raise UserError(f"--out {d}: exists and is not a directory")
    if d.is_dir():
        extra = {p.name for p in d.iterdir()} - SWEEP_FILES
        if extra:
            raise UserError(f"--out {d}: holds files that are not a sweep's "
                            f"({sorted(extra)[0]}, ...): give another directory")
        old = d / "spec.toml"
        if resume and old.exists() and old.read_text() != spec.path.read_text():
            raise UserError(f"--out {d}: holds the results of another spec: give another "
                            "directory, or --no-resume to replace them")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {d}: cannot create it: {e.strerror}") from None
    return d


def run_sweep(spec_path: Path, *, workers: int | None = None, scheduler: str | None = None,
              out: Path | None = None, resume: bool = True, record: bool = False
              ) -> dict[str, Any]:
    """The sweep of the spec at ``spec_path``; returns its summary (also DIR/summary.json)."""
    spec = load_spec(spec_path)
    todo_all = points(spec)  # every point's configuration checked before any work
    if workers is not None and workers < 1:
        raise UserError(f"--workers {workers}: must be at least 1")
    workers = workers or os.cpu_count() or 1
    d = sweep_dir(spec, out, resume)
    write_text(d / "spec.toml", spec.path.read_text())
    store = ResultStore(d / RESULTS_FILE)
    if not resume:
        store.clear()
    todo = pending(todo_all, store.point_ids())
    progress = Progress(len(todo), (*spec.grid, "seed"))
    t_start = time.monotonic()
    with StopSignals():
        c = compute(todo, spec.target, store, progress, workers=workers, scheduler=scheduler,
                    record=d / "points" if record else None)
    wall = c.wall_s
    summary = {"points": len(todo_all), "computed": progress.done,
               "skipped": len(todo_all) - len(todo), "failed": progress.failed,
               "wall_s": wall, "total_s": time.monotonic() - t_start, "workers": c.workers,
               "engine": "dask", "scheduler": c.scheduler,
               "points_per_s": progress.done / wall if wall > 0 else None,
               "steps_per_s": c.steps / wall if wall > 0 else None, "target": spec.target,
               "elf": None if spec.elf is None else str(spec.elf),
               "results": str(d / RESULTS_FILE), "stopped_by": stop.requested()}
    write_json(d / "summary.json", summary)
    return summary
