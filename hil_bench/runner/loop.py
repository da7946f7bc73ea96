"""The step loop of runs with an MCU: the plant, a controller endpoint, a pacer, a recording.

Per sample k: the pacer starts the step (real time: at t_k), the plant gives its raw
sensors, the endpoint gets them (``submit``); the plant integrates over [t_k, t_(k+1))
while the controller computes; the endpoint's answer is collected by the pacer's deadline
(``collect``), or the held command acts (a deadline miss); the command joins the plant's
delay line, so it acts from t_(k+1+d); the row is recorded by column name. Runs here
differ only in the endpoint and the pacer, so they step the same plant the same way; a SIL
run in lockstep takes the same steps as a batch of one lane (hil_bench.lanes), and
api.run_sample_by_sample runs one here with the core in-process, as the lanes' reference.
"""

from __future__ import annotations

import gc
import math
import sys
import time
from dataclasses import dataclass
from typing import Any, Protocol

import serial

from hil_bench.errors import RunError
from hil_bench.link.protocol import DUTY_FULL_SCALE
from hil_bench.plant import Plant
from hil_bench.records import Recording
from hil_bench.runner import stop
from hil_bench.runner.endpoints import Endpoint
from hil_bench.runner.schedule import Actions
from hil_bench.runner.stages import StageTimes, stamp
from hil_bench.runner.stop import StopSignals

STATUS_EVERY_S = 0.5


class Pacer(Protocol):
    name: str
    t0: float  # when the run's time started (perf_counter)

    def start(self) -> None: ...
    def begin(self, k: int) -> float: ...
    def reply_by(self, k: int, sent: float) -> float | None: ...
    def answered(self, ok: bool) -> None: ...


@dataclass
class LoopResult:
    """How the loop ended, and what it measured of itself."""

    steps: int = 0
    misses: int = 0
    completed: bool = False  # all steps ran
    stopped_by: str | None = None  # the signal that ended it early
    error: RunError | None = None  # what ended it early otherwise
    wall_s: float = 0.0
    cpu_s: float = 0.0  # the bench process, all threads
    log_s: float = 0.0  # wall time spent recording (arrays + rerun)
    skipped: int = 0  # of misses: periods that passed before the bench could start them
    stages: StageTimes | None = None  # the time of each step's stages


def run_loop(plant: Plant, endpoint: Endpoint, pacer: Pacer, recording: Recording,
             steps: int, *, status_line: bool = False, actions: Actions | None = None
             ) -> LoopResult:
    """Step the run ``steps`` times or until a signal or a RunError ends it; ``actions``
    (runner.schedule) are called at the start of their sample."""
    res = LoopResult()
    period = plant.params.period
    sense, integrate, queue, columns = plant.sense, plant.integrate, plant.queue, plant.columns
    submit, collect, held = endpoint.submit, endpoint.collect, endpoint.held
    skip, io_times = endpoint.skip, endpoint.io_times
    period_us = period * 1e6
    stages = res.stages = StageTimes(steps)
    begin, reply_by, answered, write = pacer.begin, pacer.reply_by, pacer.answered, recording.write
    clock, next_status = time.perf_counter, 0.0
    actions = actions or {}
    if pacer.name == "realtime":
        gc.collect()  # a clean heap first: 7 ms here, 50 in a busy worker, so only then
    gc.disable()  # no collector pauses inside the loop
    cpu0 = time.process_time()
    pacer.start()
    try:
        with StopSignals():
            for k in range(steps):
                if stop.requested():
                    res.stopped_by = stop.requested()
                    break
                lateness_us = begin(k)
                skipped = lateness_us >= period_us  # its whole period has passed: a stall
                if k in actions:
                    for act in actions[k]:
                        act()
                t0 = clock()
                f = sense()
                row = columns()
                t1 = clock()
                if skipped:  # no SENSOR: the plant goes on in wall-clock time, held command
                    t2 = t1
                    integrate()
                    t3 = clock()
                    reply = None
                else:
                    sent = submit(k, f)
                    t2 = clock()
                    integrate()  # [t_k, t_(k+1)) while the controller computes
                    t3 = clock()
                    reply = collect(k, reply_by(k, sent))
                t4 = clock()
                missed = reply is None
                answered(not missed)
                if missed:
                    reply = skip(k, pacer.t0 + (k + 1) * period) if skipped else held()
                    res.misses += 1
                    res.skipped += skipped
                queue(reply["duty_l"], reply["duty_r"])
                row.update(reply)
                row.update(k=k, t=k * period, gyro=f.gyro, acc_x=f.acc_x, acc_z=f.acc_z,
                           enc_l=f.enc_l, enc_r=f.enc_r, duty_act_l=plant.duty_acting[0],
                           duty_act_r=plant.duty_acting[1], lateness_us=lateness_us,
                           missed=int(missed))
                write(row)
                t5 = clock()
                res.log_s += t5 - t4
                stamp(stages, k, (t0, t1, t2, t3, t4, t5), io_times(), skipped)
                if status_line and t5 >= next_status:
                    next_status = t5 + STATUS_EVERY_S
                    print_status(row, res.misses)
            else:
                res.completed = True
    except RunError as e:
        res.error = e
    except (OSError, serial.SerialException) as e:  # the port or the disk failed under it
        res.error = failure(endpoint, e)
    finally:
        res.wall_s = clock() - pacer.t0
        res.cpu_s = time.process_time() - cpu0
        res.steps = recording.rows
        gc.enable()
        if status_line:
            print_status(None, res.misses)
    return res


def failure(endpoint: Endpoint, e: Exception) -> RunError:
    """The error for an OSError under the loop; the MCU's own death says more, if known."""
    port = endpoint.port
    error = RunError(f"{port}: the link failed: {e}" if port else f"the run failed: {e}")
    try:
        endpoint.check_alive()
    except RunError as dead:
        error = dead
    return error


def print_status(row: Any, misses: int) -> None:
    """The status line of a run at ``row`` (a row dict or record), overwritten in place;
    None ends it."""
    if row is None:
        print(file=sys.stderr)
        return
    rtt = row["rtt_ms"]
    rtt_s = f"{rtt:5.2f} ms" if math.isfinite(rtt) else "   -  "
    print(f"\rt {row['t']:6.2f} s  pitch {math.degrees(row['pitch']):+6.2f} deg  duty "
          f"{row['duty_l'] / DUTY_FULL_SCALE:+.3f}  misses {misses}  rtt {rtt_s}", end="",
          file=sys.stderr, flush=True)
