"""The Dask side of a sweep: a client of a local cluster of worker processes (127.0.0.1, no
web server at all), or of an existing scheduler whose address is checked and whose answer
is awaited for at most CONNECT_S. Every wait here (a scheduler's answer, workers joining)
wakes up every POLL_S to look at the stop flag, so a signal stops a sweep at any point of
its start-up too (raising Stopped)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import dask
from distributed import Client, Nanny, Scheduler, SpecCluster, Worker
from distributed.comm.addressing import get_address_host_port
from distributed.core import rpc
from distributed.http.routing import RoutingApplication
from distributed.security import Security
from tornado.httpserver import HTTPServer

from hil_bench.errors import RunError, UserError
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
    # Dask's statistical profiler samples the worker's stacks every 10 ms; with the GIL held
    # by a point's loop it halves the worker's speed here, and nobody looks at its profile.
    with dask.config.set({"distributed.worker.profile.enabled": False,
                          "distributed.comm.timeouts.connect": CONNECT_S}):
        if scheduler is not None:
            with _scheduler_client(check_address(scheduler)) as client:
                yield client
        else:
            n = check_workers(workers)
            # the workers' scratch space (and its lock files) in a directory of the sweep's
            # own, removed with the cluster, not dask-scratch-space left in /tmp
            with tempfile.TemporaryDirectory(prefix="hil-bench-dask-") as scratch, \
                    dask.config.set({"temporary-directory": scratch}), \
                    _local_client(n) as client:
                yield client


@contextlib.contextmanager
def _scheduler_client(address: str) -> Iterator[Any]:
    _probe(address)
    check_stop()
    try:
        client = Client(address, timeout=CONNECT_S)
    except (OSError, TimeoutError, ValueError) as e:
        raise UserError(f"--scheduler {address}: cannot connect: {e}") from None
    with client:
        if not wait_for_workers(client, 1, POLL_S):
            print(f"sweep: no worker under {address} yet; waiting up to {NO_WORKER_S:g} s "
                  "for one to join", file=sys.stderr, flush=True)
            if not wait_for_workers(client, 1, NO_WORKER_S):
                raise UserError(f"--scheduler {address}: no worker joined within "
                                f"{NO_WORKER_S:g} s")
        yield client


def _probe(address: str) -> None:
    """A UserError unless a Dask scheduler answers at ``address`` within CONNECT_S (+1 s,
    Dask's own connect timeout being CONNECT_S). Client(timeout=...) alone does not bound
    it: a server that takes the connection and says nothing (an HTTP server) holds Dask's
    handshake for ever, and one that sends junk makes it allocate what the junk says."""
    args = Security().get_connection_args("client")

    async def identity() -> dict[str, Any]:
        async with rpc(address, connection_args=args) as r:
            return await r.identity(n_workers=0)

    limit = CONNECT_S + 1.0
    try:  # an event loop of its own, in a thread (the caller may be running one: Jupyter)
        with ThreadPoolExecutor(1) as pool:
            info = pool.submit(asyncio.run, asyncio.wait_for(identity(), limit)).result()
    except TimeoutError:
        raise UserError(f"--scheduler {address}: no Dask scheduler answered within "
                        f"{limit:g} s") from None
    except OSError as e:
        raise UserError(f"--scheduler {address}: cannot connect: {e}") from None
    except Exception as e:  # noqa: BLE001 - whatever a server that is not Dask's provokes
        raise UserError(f"--scheduler {address}: not a Dask scheduler "
                        f"({type(e).__name__}: {e})") from None
    if not isinstance(info, dict) or info.get("type") != "Scheduler":
        what = info.get("type") if isinstance(info, dict) else type(info).__name__
        raise UserError(f"--scheduler {address}: a Dask {what}, not a scheduler")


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


class _NoHttp:
    """A Dask server without a web server: Scheduler and Worker start one even with no
    dashboard (Scheduler.start_unsafe calls start_http_server whatever dashboard_address
    says; /health, /metrics, ... with the scheduler's on 8787), and a sweep reads none."""

    def start_http_server(self, routes: Any, dashboard_address: Any, default_port: int = 0,
                          ssl_options: Any = None) -> None:
        self.http_application = RoutingApplication(routes)
        self.http_server = HTTPServer(self.http_application)  # never listens


class QuietScheduler(_NoHttp, Scheduler):
    pass


class QuietWorker(_NoHttp, Worker):
    pass


@contextlib.contextmanager
def _local_client(workers: int) -> Iterator[Any]:
    """A cluster of ``workers`` processes (one thread each) on 127.0.0.1. The workers are
    added after the scheduler is up, a CPU count at a time, so the wait for them can look at
    the stop flag, and a stop waits for no more than one CPU count of them to finish
    starting (Dask closes a cluster only once the workers it is starting are up)."""
    quiet = {"host": "127.0.0.1", "dashboard": False, "dashboard_address": None}
    scheduler = {"cls": QuietScheduler, "options": {**quiet, "port": 0}}
    worker = {"cls": Nanny, "options": {**quiet, "nthreads": 1, "worker_class": QuietWorker,
                                        "silence_logs": logging.ERROR}}
    with SpecCluster(scheduler=scheduler, worker=worker, workers={},
                     silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        step = os.cpu_count() or 1
        for n in range(step, workers + step, step):
            cluster.scale(min(n, workers))
            if not wait_for_workers(client, min(n, workers), START_S):
                raise RunError(f"the local cluster's workers did not start within "
                               f"{START_S:g} s")
        yield client
