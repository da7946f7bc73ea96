"""The Dask side of a sweep: a client of a local cluster of worker processes (127.0.0.1, no
web server at all), or of an existing scheduler whose address is checked and whose answer
is awaited for at most CONNECT_S. Every wait here (a scheduler's answer, workers joining)
wakes up every POLL_S to look at the stop flag, so a signal stops a sweep at any point of
its start-up too (raising Stopped). Dask itself is imported only when a cluster is used
(hil_bench.sweep.servers): a sweep small enough for its own process never pays for it."""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Iterator
from typing import Any

from hil_bench.errors import UserError
from hil_bench.runner import stop

CONNECT_S = 5.0  # a scheduler's connect and handshake, and Dask's connect timeout
POLL_S = 0.5  # how often a wait looks at the stop flag
NO_WORKER_S = 60.0  # how long a sweep waits for a worker before it gives up
START_S = 120.0  # how long the local cluster's workers may take to start (a loaded machine)
WORKERS_PER_CPU = 4  # --workers above this many per CPU is refused: each is a process


class Stopped(Exception):
    """A stop signal came while the sweep was waiting for its cluster."""


def check_stop() -> None:
    if stop.requested():
        raise Stopped(stop.requested())


def check_workers(workers: int | None) -> int:
    """The local cluster's size: ``workers``, by default the CPU count; refused below 1
    and above WORKERS_PER_CPU per CPU (more processes than that only thrash the machine)."""
    cpus = os.cpu_count() or 1
    n = cpus if workers is None else workers
    if n < 1:
        raise UserError(f"--workers {n}: must be at least 1")
    if n > WORKERS_PER_CPU * cpus:
        raise UserError(f"--workers {n}: more than {WORKERS_PER_CPU * cpus} "
                        f"({WORKERS_PER_CPU} per CPU, {cpus} CPUs here); each worker is a "
                        "process")
    return n


def check_address(scheduler: str) -> str:
    """``scheduler`` if it is a Dask address with a host and a port (tcp://HOST:PORT,
    tls://..., or HOST:PORT), else a UserError naming it."""
    from distributed.comm.addressing import get_address_host_port

    try:
        get_address_host_port(scheduler)
    except ValueError as e:
        raise UserError(f"--scheduler {scheduler!r}: not a scheduler address ({e}); give "
                        "tcp://HOST:PORT") from None
    return scheduler


@contextlib.contextmanager
def dask_client(workers: int | None, scheduler: str | None) -> Iterator[Any]:
    """A client of ``scheduler``, or of a local cluster of ``workers`` processes it starts
    and stops. Raises Stopped when a stop signal comes before the workers are there."""
    import dask

    from hil_bench.sweep.servers import local_client, scheduler_client

    # Dask's statistical profiler samples the worker's stacks every 10 ms; with the GIL held
    # by a point's loop it halves the worker's speed here, and nobody looks at its profile.
    with dask.config.set({"distributed.worker.profile.enabled": False,
                          "distributed.comm.timeouts.connect": CONNECT_S}):
        if scheduler is not None:
            with scheduler_client(check_address(scheduler)) as client:
                yield client
        else:
            n = check_workers(workers)
            # the workers' scratch space (and its lock files) in a directory of the sweep's
            # own, removed with the cluster, not dask-scratch-space left in /tmp
            with tempfile.TemporaryDirectory(prefix="hil-bench-dask-") as scratch, \
                    dask.config.set({"temporary-directory": scratch}), \
                    local_client(n) as client:
                yield client


def wait_for_workers(client: Any, n: int, limit_s: float) -> bool:
    """Whether ``n`` workers are there within ``limit_s``; Stopped on a stop signal."""
    deadline = time.monotonic() + limit_s
    while True:
        check_stop()
        try:
            client.wait_for_workers(n, timeout=POLL_S)
            return True
        except TimeoutError:
            if time.monotonic() >= deadline:
                return False
