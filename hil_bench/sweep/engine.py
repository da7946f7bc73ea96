"""Running a sweep's points on Dask: a LocalCluster of worker processes on 127.0.0.1 (the
default), or an existing scheduler by its address. Points go to the workers in batches of
about BATCH_S of work each (a task per point would be overhead-bound), and each finished
batch is appended to the results at once."""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil_bench.errors import UserError
from hil_bench.runner import stop
from hil_bench.sweep.results import ResultStore, row
from hil_bench.sweep.spec import Point

BATCH_S = 0.5  # seconds of work per task
SIL_STEPS_PER_S = 40_000  # one worker (measured 41,000-48,000), for sizing batches
VMCU_STEPS_PER_S = 800


def run_batch(points: list[Point], target: str, record: str | None) -> list[dict[str, Any]]:
    """On a worker: each point as a single run; a point that fails is a row with its error."""
    from hil_bench.api import run_config

    rows = []
    for p in points:
        out = None if record is None else Path(record) / p.point_id
        try:
            res = run_config(p.cfg, target=target, pacing="lockstep" if target != "sil" else None,
                             out=out, force=True, rerun=out is not None, elf=p.elf)
            rows.append(row(p, res.summary))
        except Exception as e:  # noqa: BLE001 - any failure of a point is its row's error
            rows.append(row(p, None, f"{type(e).__name__}: {e}"))
    return rows


def warm_up() -> None:
    """On every worker, before the points: load (and if needed build) the core library, so
    that a worker's one-time start-up is not counted as the points' time."""
    from hil_bench.core import load_lib

    load_lib()


def batches(points: list[Point], target: str, workers: int) -> list[list[Point]]:
    """Tasks of about BATCH_S each, but at least four per worker while points last."""
    if not points:
        return []
    rate = SIL_STEPS_PER_S if target == "sil" else VMCU_STEPS_PER_S
    per = max(1, int(BATCH_S * rate / max(1, points[0].cfg.steps)))
    per = min(per, max(1, math.ceil(len(points) / (4 * workers))))
    return [points[i : i + per] for i in range(0, len(points), per)]


@contextlib.contextmanager
def dask_client(workers: int, scheduler: str | None) -> Iterator[Any]:
    """A client of ``scheduler``, or of a LocalCluster of ``workers`` processes it starts
    and stops (no dashboard, 127.0.0.1 only)."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError) as e:
            raise UserError(f"--scheduler {scheduler}: cannot connect: {e}") from None
        with client:
            try:
                client.wait_for_workers(1, timeout=60)
            except TimeoutError:
                raise UserError(f"--scheduler {scheduler}: no worker joined within 60 s"
                                ) from None
            yield client
        return
    # Dask's statistical profiler samples the worker's stacks every 10 ms; with the GIL held
    # by a point's loop it halves the worker's speed here, and nobody looks at its profile.
    with dask.config.set({"distributed.worker.profile.enabled": False}), LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address=None, silence_logs=logging.ERROR) as cluster, Client(
            cluster) as client:
        yield client


@dataclass
class Progress:
    """Points done / failed, the rate and the time left, on one line of stderr."""

    total: int
    keys: tuple[str, ...] = ()  # the columns that name a point in a failure's line
    done: int = 0
    failed: int = 0
    t0: float = field(default_factory=time.monotonic)
    _next: float = 0.0

    def add(self, rows: list[dict[str, Any]]) -> None:
        for r in rows:
            self.done += 1
            if r["error"]:
                self.failed += 1
                values = ", ".join(f"{k}={v}" for k, v in r.items()
                                   if k not in ("point_id", "error") and k in self.keys)
                print(f"\nsweep: point {r['point_id']} ({values}) failed: {r['error']}",
                      file=sys.stderr)
        now = time.monotonic()
        if now >= self._next or self.done == self.total:
            self._next = now + (0.2 if sys.stderr.isatty() else 5.0)
            rate = self.done / max(now - self.t0, 1e-9)
            left = (self.total - self.done) / rate if rate > 0 else math.inf
            end = "" if sys.stderr.isatty() else "\n"
            print(f"\rsweep: {self.done}/{self.total} points, {self.failed} failed, "
                  f"{rate:.1f} points/s, {left:.0f} s left ", end=end, file=sys.stderr,
                  flush=True)


def run_points(client: Any, todo: list[Point], target: str, store: ResultStore,
               record: Path | None, progress: Progress) -> int:
    """Run ``todo`` on ``client``'s workers, appending rows as batches finish; returns the
    plant steps computed. A stop signal cancels what has not started."""
    from distributed import as_completed

    workers = max(1, len(client.scheduler_info().get("workers", {})))
    futures = {client.submit(run_batch, b, target, None if record is None else str(record),
                             pure=False): b for b in batches(todo, target, workers)}
    steps = 0
    for fut in as_completed(futures):
        if stop.requested():
            client.cancel(list(futures))
            break
        try:
            rows = fut.result()
        except Exception as e:  # noqa: BLE001 - the worker died under the batch
            rows = [row(p, None, f"worker failed: {type(e).__name__}: {e}")
                    for p in futures[fut]]
        store.append(rows)
        progress.add(rows)
        steps += sum(int(r.get("steps") or 0) for r in rows)
    return steps


@dataclass
class Computed:
    steps: int  # plant steps of the points computed
    scheduler: str | None  # the scheduler's address
    workers: int
    wall_s: float  # the points' time, the cluster's start-up left out


def compute(todo: list[Point], target: str, store: ResultStore, progress: Progress, *,
            workers: int, scheduler: str | None = None, record: Path | None = None
            ) -> Computed:
    """``todo`` on a cluster (a LocalCluster of ``workers``, or ``scheduler``'s), every
    finished batch appended to ``store``, which is compacted at the end however it ends."""
    if not todo:
        return Computed(0, scheduler, workers, 0.0)
    with dask_client(workers, scheduler) as client:
        address = client.scheduler.address
        workers = len(client.scheduler_info()["workers"])
        client.run(warm_up)
        t0 = progress.t0 = time.monotonic()
        try:
            steps = run_points(client, todo, target, store, record, progress)
        finally:
            store.compact()
        wall = time.monotonic() - t0
    print(file=sys.stderr)
    return Computed(steps, address, workers, wall)
