"""Running a sweep's points on Dask (the cluster: hil_bench.sweep.cluster). Points go to
the workers in batches of about BATCH_S of work each (a task per point would be
overhead-bound), and each finished batch is appended to the results at once. Waiting for
batches wakes up every POLL_S: a stop signal cancels what has not finished, and a cluster
left without workers says so and gives up after NO_WORKER_S."""

from __future__ import annotations

import math
import queue
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil_bench.errors import RunError
from hil_bench.runner import stop
from hil_bench.sweep.cluster import NO_WORKER_S, POLL_S, Stopped, dask_client
from hil_bench.sweep.results import ResultStore, row
from hil_bench.sweep.spec import Point

BATCH_S = 0.5  # seconds of work per task
# one worker, for sizing batches: SIL points in lanes (measured 520,000-560,000 with the
# machine busy), points in the virtual MCU
LANES_STEPS_PER_S = 400_000
VMCU_STEPS_PER_S = 800


def run_batch(points: list[Point], target: str, record: str | None) -> list[dict[str, Any]]:
    """On a worker: the points a batch of SIL lanes takes (hil_bench.lanes) all at once,
    the others each as a single run; a point that fails is a row with its error."""
    from hil_bench.api import run_config

    rows: dict[str, dict[str, Any]] = {}
    if target == "sil" and record is None:
        rows.update(_run_lanes(points))
    for p in points:
        if p.point_id in rows:
            continue
        out = None if record is None else Path(record) / p.point_id
        try:
            res = run_config(p.cfg, target=target, pacing="lockstep" if target != "sil" else None,
                             out=out, force=True, rerun=out is not None, elf=p.elf)
            rows[p.point_id] = row(p, res.summary)
        except Exception as e:  # noqa: BLE001 - any failure of a point is its row's error
            rows[p.point_id] = row(p, None, f"{type(e).__name__}: {e}")
    return [rows[p.point_id] for p in points]


def _run_lanes(points: list[Point]) -> dict[str, dict[str, Any]]:
    """The rows of the points lanes take, in groups of one rate and length; a group that
    fails is left to the single runs (which then give each point its own error)."""
    from hil_bench import lanes

    groups: dict[tuple[float, int], list[Point]] = {}
    for p in points:
        if p.elf is None:
            groups.setdefault((p.cfg.vehicle.sampling.rate_hz, p.cfg.steps), []).append(p)
    rows = {}
    for group in groups.values():
        try:
            results = lanes.run_lanes([p.cfg for p in group])
        except Exception:  # noqa: BLE001 - the single runs say what is wrong, point by point
            continue
        rows.update({p.point_id: row(p, r.summary) for p, r in zip(group, results, strict=True)})
    return rows


def warm_up() -> None:
    """On every worker, before the points: load (and if needed build) the core library, so
    that a worker's one-time start-up is not counted as the points' time."""
    from hil_bench.core import load_lib

    load_lib()


def batches(points: list[Point], target: str, workers: int, per_worker: int = 4
            ) -> list[list[Point]]:
    """Tasks of about BATCH_S each, but at least ``per_worker`` per worker while points
    last (so that no worker waits for another's last task)."""
    if not points:
        return []
    rate = LANES_STEPS_PER_S if target == "sil" else VMCU_STEPS_PER_S
    per = max(1, int(BATCH_S * rate / max(1, points[0].cfg.steps)))
    per = min(per, max(1, math.ceil(len(points) / (per_worker * workers))))
    return [points[i : i + per] for i in range(0, len(points), per)]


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


class _Finished:
    """Futures as they finish, waited for POLL_S at a time so that a stop signal is seen
    within POLL_S, and a cluster left without workers is seen too (one line when it
    happens, a RunError after NO_WORKER_S)."""

    def __init__(self, client: Any, futures: list[Any]) -> None:
        self.client = client
        self.queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        for f in futures:
            f.add_done_callback(self.queue.put)  # called from Dask's callback thread
        self.alone_since: float | None = None

    def next(self) -> Any | None:
        """The next future to finish; None when a stop signal came."""
        while not stop.requested():
            try:
                return self.queue.get(timeout=POLL_S)
            except queue.Empty:
                self._check_workers()
        return None

    def result(self, fut: Any) -> tuple[bool, Any]:
        """(True, ``fut``'s result) once it is here; (False, None) when a stop signal came.
        Waited for as next() waits: a worker that dies after its task finished but before
        the result is fetched loses the result, and Dask computes it again when a worker
        joins, so a plain ``fut.result()`` would wait for that for ever. The result is
        fetched once the task is done (again), so that a timed-out fetch leaves nothing
        behind (its inner waits would log "Task exception was never retrieved")."""
        from distributed import wait

        while not stop.requested():
            try:
                wait(fut, timeout=POLL_S)
                return True, fut.result(timeout=POLL_S)
            except TimeoutError:
                if fut.status == "error":  # the task's own TimeoutError
                    raise
                self._check_workers()
        return False, None

    def _check_workers(self) -> None:
        try:
            n = self.client.scheduler_info(n_workers=0)["n_workers"]
        except Exception:  # noqa: BLE001 - a scheduler that does not answer has no worker
            n = 0
        now = time.monotonic()
        if n:
            self.alone_since = None
        elif self.alone_since is None:
            self.alone_since = now
            print(f"\nsweep: no worker is left; waiting up to {NO_WORKER_S:g} s for one to "
                  "join (Ctrl-C stops)", file=sys.stderr, flush=True)
        elif now - self.alone_since >= NO_WORKER_S:
            raise RunError(f"no worker for {NO_WORKER_S:g} s: the sweep stopped with what is "
                           "finished (run the sweep again to compute the rest)")


def warm_up_workers(client: Any) -> None:
    """warm_up on every worker, waited for as _Finished waits; Stopped on a stop signal."""
    workers = list(client.scheduler_info()["workers"])
    futures = [client.submit(warm_up, workers=[w], allow_other_workers=True, pure=False)
               for w in workers]
    finished = _Finished(client, futures)
    for _ in futures:
        fut = finished.next()
        # result() raises the error of a worker that cannot load the core (one line)
        if fut is None or not finished.result(fut)[0]:  # a stop signal
            client.cancel(futures)
            raise Stopped(stop.requested())


def run_points(client: Any, todo: list[Point], target: str, store: ResultStore,
               record: Path | None, progress: Progress) -> int:
    """Run ``todo`` on ``client``'s workers, appending rows as batches finish; returns the
    plant steps computed. A stop signal cancels what has not finished."""
    workers = max(1, client.scheduler_info(n_workers=0)["n_workers"])
    futures = {client.submit(run_batch, b, target, None if record is None else str(record),
                             pure=False): b for b in batches(todo, target, workers)}
    finished = _Finished(client, list(futures))
    steps = 0
    try:
        for _ in range(len(futures)):
            fut = finished.next()
            if fut is None:
                break
            try:
                here, rows = finished.result(fut)
            except RunError:  # no worker for NO_WORKER_S: the sweep's end, not the batch's
                raise
            except Exception as e:  # noqa: BLE001 - the worker died under the batch
                here, rows = True, [row(p, None, f"worker failed: {type(e).__name__}: {e}")
                                    for p in futures[fut]]
            if not here:
                break
            store.append(rows)
            progress.add(rows)
            steps += sum(int(r.get("steps") or 0) for r in rows)
    finally:  # stopped, or no worker: what has not run is taken off the scheduler
        client.cancel([f for f in futures if not f.done()])
    return steps


@dataclass
class Computed:
    steps: int  # plant steps of the points computed
    scheduler: str | None  # the scheduler's address
    workers: int
    wall_s: float  # the points' time, the cluster's start-up left out
    engine: str = "dask"  # or "local": in the sweep's own process (compute_here)


# A sweep whose points all run in lanes and would take less than this on one core runs in
# the sweep's own process: a local cluster takes longer than that to start (1.5-3 s here).
HERE_MAX_S = 2.0


def fits_here(todo: list[Point], target: str) -> bool:
    """``todo`` is SIL points of our controller (they run in lanes), less than HERE_MAX_S
    of work."""
    if target != "sil" or any(p.elf is not None for p in todo):
        return False
    return sum(p.cfg.steps for p in todo) / LANES_STEPS_PER_S < HERE_MAX_S


def compute_here(todo: list[Point], store: ResultStore, progress: Progress) -> Computed:
    """``todo`` (``fits_here``) in this process, a batch at a time: every finished batch
    appended to ``store`` (compacted at the end), a stop signal seen between batches."""
    t0 = progress.t0 = time.monotonic()
    steps = 0
    try:
        for batch in batches(todo, "sil", 1, per_worker=1):
            if stop.requested():
                break
            # a point left to a single run (its lanes failed) that a signal cut short is
            # not a result: it is computed again next time
            rows = [r for r in run_batch(batch, "sil", None) if not r.get("stopped_by")]
            if rows:
                store.append(rows)
            progress.add(rows)
            steps += sum(int(r.get("steps") or 0) for r in rows)
    finally:
        store.compact()
    print(file=sys.stderr)
    return Computed(steps, None, 1, time.monotonic() - t0, engine="local")


def compute(todo: list[Point], target: str, store: ResultStore, progress: Progress, *,
            workers: int | None, scheduler: str | None = None, record: Path | None = None
            ) -> Computed:
    """``todo`` on a cluster (a LocalCluster of ``workers``, or ``scheduler``'s), every
    finished batch appended to ``store``, which is compacted at the end however it ends."""
    if not todo:
        return Computed(0, scheduler, workers or 0, 0.0)
    with dask_client(workers, scheduler) as client:
        return compute_on(client, todo, target, store, progress, record)


def compute_on(client: Any, todo: list[Point], target: str, store: ResultStore,
               progress: Progress, record: Path | None = None) -> Computed:
    """``todo`` on ``client``'s cluster, as compute() does."""
    address = client.scheduler.address
    workers = client.scheduler_info(n_workers=0)["n_workers"]
    warm_up_workers(client)
    t0 = progress.t0 = time.monotonic()
    try:
        steps = run_points(client, todo, target, store, record, progress)
    finally:
        store.compact()
    print(file=sys.stderr)
    return Computed(steps, address, workers, time.monotonic() - t0)
