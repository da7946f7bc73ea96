"""Waiting for evidence of a state, never for a fixed time: a loaded machine (2 cores, several
test sessions) may take many times longer than an idle one to reach any state, so a test
polls for what shows the state (a file, a row count, a line) within a generous bound and,
when the bound passes, fails saying what it waited for."""

from __future__ import annotations

import os
import select
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np

from hil_bench.records import ARRAYS_FILE

T = TypeVar("T")

TIMEOUT = 120.0  # s: far beyond any state's time on an idle machine; only a hang reaches it


def wait_for(predicate: Callable[[], T], what: str, timeout: float = TIMEOUT,
             proc: subprocess.Popen | None = None, every: float = 0.05) -> T:
    """Poll ``predicate`` until it returns something true and return that; fail naming
    ``what`` after ``timeout`` s, or at once (with its output) if ``proc`` exits first."""
    deadline = time.monotonic() + timeout
    while True:
        got = predicate()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"exit {proc.returncode} while waiting for {what}:\n"
                                 f"{out or ''}{err or ''}")
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {timeout:g} s for {what}")
        time.sleep(every)


def rows_recorded(run_dir: Path) -> int:
    """Rows a running run has written so far into its arrays.npy (0 before the file or its
    first row is there). Read, not memory-mapped: the run may cut the file as it ends."""
    try:
        arr = np.load(run_dir / ARRAYS_FILE)
    except (OSError, ValueError, EOFError):  # not there yet, or cut while being read
        return 0
    return int(arr["valid"].sum())


def wait_for_rows(run_dir: Path, n: int, proc: subprocess.Popen | None = None,
                  timeout: float = TIMEOUT) -> int:
    """Wait until the run in ``run_dir`` has recorded at least ``n`` samples."""
    return wait_for(lambda: (r := rows_recorded(run_dir)) >= n and r,
                    f"{n} rows in {run_dir / ARRAYS_FILE}", timeout, proc)


def wait_for_line(proc: subprocess.Popen, text: str, timeout: float = TIMEOUT) -> str:
    """Read ``proc``'s stderr until a line holding ``text`` has come; returns what was read.
    It reads the pipe's descriptor, so ``proc.communicate()`` afterwards gets the rest."""
    assert proc.stderr is not None
    fd, got = proc.stderr.fileno(), b""
    deadline = time.monotonic() + timeout
    while not any(text in line for line in got.decode(errors="replace").split("\n")[:-1]):
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"waited {timeout:g} s for a line {text!r} on stderr; "
                                 f"got {got.decode(errors='replace')!r}")
        if select.select([fd], [], [], min(left, 0.5))[0]:
            chunk = os.read(fd, 65536)
            if not chunk:  # the process closed its stderr: it ended without the line
                raise AssertionError(f"exit {proc.wait()} before a line {text!r}:\n"
                                     f"{got.decode(errors='replace')}")
            got += chunk
    return got.decode(errors="replace")
