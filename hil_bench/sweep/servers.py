"""The Dask servers and clients of a sweep's cluster (hil_bench.sweep.cluster opens them):
a local cluster whose scheduler and workers serve no web pages, and a client of a
scheduler given by address, checked before Dask's own client is trusted with it."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import sys
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from distributed import Client, Nanny, Scheduler, SpecCluster, Worker
from distributed.core import rpc
from distributed.http.routing import RoutingApplication
from distributed.security import Security
from distributed.utils import silence_logging_cmgr
from tornado.httpserver import HTTPServer

from hil_bench.errors import RunError, UserError
from hil_bench.sweep.cluster import (
    CONNECT_S,
    NO_WORKER_S,
    POLL_S,
    START_S,
    check_stop,
    wait_for_workers,
)


@contextlib.contextmanager
def scheduler_client(address: str) -> Iterator[Any]:
    probe(address)
    check_stop()
    try:
        client = Client(address, timeout=CONNECT_S)
    except (OSError, TimeoutError, ValueError) as e:
        raise UserError(f"--scheduler {address}: cannot connect: {e}") from None
    # Dask's warnings (a lost result "rescheduled", ...) would come between the sweep's own
    # lines, which say what matters; a local cluster silences them the same way
    with client, silence_logging_cmgr(logging.ERROR):
        if not wait_for_workers(client, 1, POLL_S):
            print(f"sweep: no worker under {address} yet; waiting up to {NO_WORKER_S:g} s "
                  "for one to join", file=sys.stderr, flush=True)
            if not wait_for_workers(client, 1, NO_WORKER_S):
                raise UserError(f"--scheduler {address}: no worker joined within "
                                f"{NO_WORKER_S:g} s")
        yield client


def probe(address: str) -> None:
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
def local_client(workers: int) -> Iterator[Any]:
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
