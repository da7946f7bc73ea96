"""``hil-bench sweep``'s work: check the spec, the workers or the scheduler's address and
the output directory, own the directory (a lock), skip the points already in its results
(resume), run the rest on Dask, write the sweep's summary.

Nothing is written before the cluster is up: a sweep that ends before (a user error, a
scheduler that fails, a stop signal during the cluster's start) takes back the directory
and lock file it created; a stop signal later writes what there is (the results so far,
the summary with stopped_by)."""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil_bench.errors import UserError
from hil_bench.records import write_json
from hil_bench.rundir import RUNS_DIR, write_text
from hil_bench.runner import stop
from hil_bench.runner.stop import StopSignals
from hil_bench.sweep.cluster import Stopped, check_address, check_workers, dask_client
from hil_bench.sweep.engine import Computed, Progress, compute_here, compute_on, fits_here
from hil_bench.sweep.results import JOURNAL_DIR, RESULTS_FILE, ResultStore
from hil_bench.sweep.resume import pending
from hil_bench.sweep.spec import Point, Spec, load_spec, points

LOCK_FILE = ".lock"  # held (flock) by the sweep that owns the directory; never deleted
SWEEP_FILES = {RESULTS_FILE, "summary.json", "spec.toml", "points", JOURNAL_DIR, LOCK_FILE}
# Files written whole go to ".<name>.<...>.tmp" first (rundir.write_text, ResultStore): a
# killed sweep can leave one, which the directory's next owner deletes.
TMP_OF = tuple(f".{name}." for name in ("results.parquet", "summary.json", "spec.toml"))


def sweep_dir(spec: Spec, out: Path | None) -> Path:
    """DIR (default runs/sweep-<spec name>), not yet created."""
    d = out if out is not None else RUNS_DIR / f"sweep-{spec.path.stem}"
    if d.exists() and not d.is_dir():
        raise UserError(f"--out {d}: exists and is not a directory")
    return d


@dataclass
class Claim:
    """A sweep directory this sweep owns, and what it created to own it."""

    path: Path
    created: Path | None  # the outermost directory created (``path`` or a parent)
    lock: Path | None  # the lock file, when this sweep created it
    started: bool = False  # the sweep has written into it (its spec)

    def take_back(self) -> None:
        """Remove the lock file and the directories this sweep created (when empty)."""
        if self.lock is not None:
            self.lock.unlink(missing_ok=True)
        if self.created is None:
            return
        for p in (self.path, *self.path.parents):
            with contextlib.suppress(OSError):
                p.rmdir()
            if p == self.created:
                break


@contextlib.contextmanager
def owned(d: Path, spec: Spec, resume: bool) -> Iterator[Claim]:
    """``d`` created if missing and locked for this sweep alone (a second sweep into it is
    refused at once). A sweep that ends before it has started (a user error, a scheduler
    that fails, a stop signal during the cluster's start) takes back what it created."""
    created = _first_missing(d)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {d}: cannot create it: {e.strerror}") from None
    lock = d / LOCK_FILE
    claim = Claim(d, created, None if lock.exists() else lock)
    with _locked(lock, d):
        try:
            _check_contents(d, spec, resume)
            yield claim
        finally:
            if not claim.started:
                claim.take_back()  # still locked: the lock file goes before the lock


def _first_missing(d: Path) -> Path | None:
    """The outermost directory of ``d`` (itself or a parent) that does not exist yet."""
    missing = None
    for p in (d, *d.parents):
        if p.exists():
            break
        missing = p
    return missing


@contextlib.contextmanager
def _locked(lock: Path, d: Path) -> Iterator[None]:
    """An exclusive flock on the file ``lock``, not waited for: another sweep holds it, or
    this one does. The file that was locked must still be ``lock`` (a sweep that took its
    directory back may have deleted it meanwhile)."""
    try:
        fh = open(lock, "a+")  # noqa: SIM115 - closed below, after the lock's whole life
    except OSError as e:
        raise UserError(f"--out {d}: cannot write there: {e.strerror}") from None
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if os.fstat(fh.fileno()).st_ino != os.stat(lock).st_ino:
                raise FileNotFoundError
        except (BlockingIOError, FileNotFoundError):
            fh.seek(0)
            pid = fh.read().strip() or "?"
            raise UserError(f"--out {d}: another sweep (pid {pid}) is writing there: wait "
                            "for it, or give another --out") from None
        fh.truncate(0)
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        yield
    finally:
        fh.close()  # releases the lock


def _check_contents(d: Path, spec: Spec, resume: bool) -> None:
    """A sweep directory of this spec (or, with --no-resume, of any): nothing else's.
    Temporary files a killed sweep left are deleted (the lock says no one writes them)."""
    names = set()
    for p in d.iterdir():
        if p.name.startswith(TMP_OF) and p.name.endswith(".tmp"):
            p.unlink(missing_ok=True)
        else:
            names.add(p.name)
    extra = names - SWEEP_FILES
    if extra:
        raise UserError(f"--out {d}: holds files that are not a sweep's "
                        f"({sorted(extra)[0]}, ...): give another directory")
    old = d / "spec.toml"
    if resume and old.exists() and old.read_text() != spec.path.read_text():
        raise UserError(f"--out {d}: holds the results of another spec: give another "
                        "directory, or --no-resume to replace them")


def run_sweep(spec_path: Path, *, workers: int | None = None, scheduler: str | None = None,
              out: Path | None = None, resume: bool = True, record: bool = False
              ) -> dict[str, Any]:
    """The sweep of the spec at ``spec_path``; returns its summary (also DIR/summary.json)."""
    spec = load_spec(spec_path)
    todo_all = points(spec)  # every point's configuration checked before any work
    default_cluster = scheduler is None and workers is None and not record
    if scheduler is None:
        workers = check_workers(workers)
    else:
        check_address(scheduler)
    d = sweep_dir(spec, out)
    t_start = time.monotonic()
    with StopSignals(), owned(d, spec, resume) as claim:
        store = ResultStore(d / RESULTS_FILE) if resume else None  # damaged: refused
        done = store.point_ids() if store is not None else set()
        todo = pending(todo_all, done)
        progress = Progress(len(todo), (*spec.grid, "seed"))
        c = Computed(0, scheduler, workers or 0, 0.0)
        try:
            if todo and default_cluster and fits_here(todo, spec.target):
                store = _start(claim, spec, store)  # too small for a cluster's start
                c = compute_here(todo, store, progress)
            elif todo:
                with dask_client(workers, scheduler) as client:
                    store = _start(claim, spec, store)
                    c = compute_on(client, todo, spec.target, store, progress,
                                   d / "points" if record else None)
            else:
                store = _start(claim, spec, store)
        except Stopped:  # a signal while the cluster started: nothing written if not begun
            pass
        summary = _summary(todo_all, todo, progress, c, t_start, spec, d)
        if claim.started:
            write_json(d / "summary.json", summary)
    return summary


def _start(claim: Claim, spec: Spec, store: ResultStore | None) -> ResultStore:
    """The sweep's first writes, once its cluster is up: its spec, and with --no-resume
    (``store`` None) the old results deleted."""
    claim.started = True
    write_text(claim.path / "spec.toml", spec.path.read_text())
    return store if store is not None else ResultStore(claim.path / RESULTS_FILE, load=False)


def _summary(todo_all: list[Point], todo: list[Point], progress: Progress, c: Computed,
             t_start: float, spec: Spec, d: Path) -> dict[str, Any]:
    wall = c.wall_s
    return {"points": len(todo_all), "computed": progress.done,
            "skipped": len(todo_all) - len(todo), "failed": progress.failed,
            "wall_s": wall, "total_s": time.monotonic() - t_start, "workers": c.workers,
            "engine": c.engine, "scheduler": c.scheduler,
            "points_per_s": progress.done / wall if wall > 0 else None,
            "steps_per_s": c.steps / wall if wall > 0 else None, "target": spec.target,
            "elf": None if spec.elf is None else str(spec.elf),
            "results": str(d / RESULTS_FILE), "stopped_by": stop.requested()}
