"""Pacers: when each step starts and how long the controller may take to answer.

``Lockstep`` never waits for the clock: the plant advances as soon as the controller has
answered (a SIL run, whose controller answers at once, and HIL lockstep runs). ``Realtime``
starts step k at t0 + k T on an absolute schedule (sleep to just before, then spin: no
drift) and gives the controller until t_(k+1): a later answer is a deadline miss. After a
stall of the bench itself the MCU still gets one full period from its SENSOR, but not after
a miss: a run of misses (a link loss) would otherwise make every step later than the last.
"""

from __future__ import annotations

import math
import time

PACINGS = ("realtime", "lockstep")  # a run's pacing (the virtual MCU's time modes too)
SPIN_S = 0.001  # sleep to this long before a deadline, then spin
START_DELAY_S = 0.05  # from the pacer's start to the first step


class Lockstep:
    """No clock: every step starts at once and waits for its answer (reply_by None)."""

    name = "lockstep"
    t0 = 0.0

    def start(self) -> None:
        self.t0 = time.perf_counter()

    def begin(self, k: int) -> float:
        """Wait for step k's start; its lateness [us] (NaN: not paced)."""
        return math.nan

    def reply_by(self, k: int, sent: float) -> float | None:
        return None

    def answered(self, ok: bool) -> None:
        """Whether the step's answer came in time (here always)."""


class Realtime:
    """Steps on wall-clock deadlines t0 + k ``period``."""

    name = "realtime"

    def __init__(self, period: float) -> None:
        self.period = period
        self.t0 = 0.0
        self._missed = False  # the last step's answer missed its deadline

    def start(self) -> None:
        """The schedule's origin t0, a moment from now (time for the first step's set-up)."""
        self.t0 = time.perf_counter() + START_DELAY_S

    def begin(self, k: int) -> float:
        deadline = self.t0 + k * self.period
        wait_until(deadline)
        return (time.perf_counter() - deadline) * 1e6

    def reply_by(self, k: int, sent: float) -> float:
        """Until t_(k+1), or a full period from the SENSOR if the step itself started late
        (unless the last step missed: then it started late because it waited for that)."""
        due = self.t0 + (k + 1) * self.period
        return due if self._missed else max(due, sent + self.period)

    def answered(self, ok: bool) -> None:
        self._missed = not ok


def make_pacer(pacing: str, period: float) -> Lockstep | Realtime:
    return Realtime(period) if pacing == "realtime" else Lockstep()


def wait_until(deadline: float) -> None:
    """Sleep to SPIN_S before the deadline, then spin: sleep alone overshoots ~1 ms."""
    remaining = deadline - time.perf_counter()
    if remaining > SPIN_S:
        time.sleep(remaining - SPIN_S)
    while time.perf_counter() < deadline:
        pass
