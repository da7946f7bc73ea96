"""Stopping by signal: SIGINT, SIGTERM and SIGHUP end a run at the next sample instead of
killing it mid-write, and a second one during the shutdown only hurries it (no waiting for
a board that ignores STOP), so every way of stopping leaves a complete run directory.

``StopSignals`` installs the handlers for as long as it is entered (nested entries share
one installation: a command running several runs enters it once around all of them).
Signals can only be caught in the main thread; elsewhere it does nothing.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType
from typing import Any

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _State:
    depth = 0
    old: dict[int, Any] = {}
    received: list[int] = []


def requested() -> str | None:
    """The name of the first stop signal received since the outermost entry, or None."""
    return signal.Signals(_State.received[0]).name if _State.received else None


def hurry() -> bool:
    """A second stop signal came: shut down without waiting for anything."""
    return len(_State.received) >= 2


def exit_code(stopped_by: str | None) -> int:
    """130 for SIGINT, 128 + n for signal n, 0 when not stopped."""
    return 128 + int(signal.Signals[stopped_by]) if stopped_by else 0


def _handle(signum: int, frame: FrameType | None) -> None:
    _State.received.append(signum)


class StopSignals:
    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            if _State.depth == 0:
                _State.received = []
                _State.old = {sig: signal.signal(sig, _handle) for sig in SIGNALS}
            _State.depth += 1
        return self

    def __exit__(self, *exc: object) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        _State.depth -= 1
        if _State.depth == 0:
            for sig, old in _State.old.items():
                signal.signal(sig, old)
