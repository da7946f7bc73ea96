"""Many SIL runs stepped together: B lanes through one loop, the controllers in one C call.

A lane is one run's configuration. Per sample, one compiled kernel takes every lane's
sensors and plant step (hil_bench.plant.lanes), one call of the core's
``hil_ctrl_step_batch`` steps every lane's controller, and a second kernel records the
controllers' outputs into the lanes' rows. Between two samples with events, and while no
lane has a sensor fault, a third kernel runs that sequence for a whole span of samples in
one call, calling the core's step through its address. Each lane is set up by the same code as a
single run's plant (Plant, Sensors, params_for_run, runner.schedule) and keeps its own
generators, so a lane's record and summary do not depend on its neighbours.

``run_lanes`` runs a batch in memory (sweeps, push-limit, the robustness map);
``run_one`` is a single SIL run (``hil-bench sim``, the API's SIL target) as a batch of
one, its rows written in place into the run's recording as they are made. Both equal the
sample-by-sample loop of runner/loop.py with the core in-process to the bit
(tests/test_lanes.py).

A scenario's events act on the lane's own Plant, as in a single run, at the start of
their sample; the lane's rows of the kernels' arrays are then refreshed from it. While a
sensor fault is active, the lane's raw values go through the single run's fault code
(Sensors._faulty) after the kernel. Link events are skipped, as in any SIL run.
"""

from __future__ import annotations

import bisect
import ctypes as C
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil_bench.config import RunConfig
from hil_bench.core import Abi, Output, Sensor, load_lib
from hil_bench.errors import RunError
from hil_bench.link.protocol import DUTY_FULL_SCALE
from hil_bench.params import params_for_run
from hil_bench.plant import lanes as kernels
from hil_bench.plant.plant import Plant
from hil_bench.plant.sensors import NOISE_BLOCK, SensorFrame
from hil_bench.records import DTYPE, Recording
from hil_bench.runner import schedule, stop
from hil_bench.runner.loop import STATUS_EVERY_S, LoopResult, print_status
from hil_bench.runner.stop import StopSignals
from hil_bench.runner.summary import outcome, run_figures

# hil_ctrl_step_batch(ctrl, sensors, outputs, n), as the span kernel calls it
STEP_BATCH = C.CFUNCTYPE(None, C.c_void_p, C.c_void_p, C.c_void_p, C.c_uint16)
ONE_RUN_SPAN = 256  # samples a single run steps between looks at the stop flag (~1 ms)
STAGES = ("setup", "events", "plant", "faults", "controllers", "record", "summaries")


@dataclass
class LaneResult:
    arrays: np.ndarray  # records.DTYPE, one row per sample (a view: strided across lanes)
    summary: dict[str, Any]


def run_lanes(cfgs: Sequence[RunConfig], times: dict[str, float] | None = None
              ) -> list[LaneResult]:
    """Every configuration of ``cfgs`` (the same rate and number of steps) as a SIL run, all
    at once. ``times`` gets the seconds of each of STAGES, for the benchmark: the samples
    are then stepped one by one, each stage on its own (the same bits, slower)."""
    if not cfgs:
        return []
    steps, rate = cfgs[0].steps, cfgs[0].vehicle.sampling.rate_hz
    if any(c.steps != steps or c.vehicle.sampling.rate_hz != rate for c in cfgs):
        raise ValueError("lanes of one batch share their rate and their number of steps")
    lap = _Laps()
    lanes = _Lanes(cfgs, np.zeros((steps, len(cfgs)), DTYPE))  # sample-major rows
    ctrl = _Controllers(cfgs)
    lap("setup")
    k = 0
    while k < steps:
        if times is None:
            k = lanes.advance(k, steps, ctrl)
            continue
        # timed stage by stage: a sample at a time, each stage on its own
        lanes.events(k)
        lap("events")
        lanes.one_sample(k, ctrl, lap)
        k += 1
    # each lane's rows are a strided view of the sample-major array (a copy to lane-major
    # took a sixth of a batch, and sweeps keep only the summaries)
    results = [LaneResult(lanes.rec[:, b], lanes.summary(b, lanes.rec[:, b]))
               for b in range(len(cfgs))]
    lap("summaries")
    if times is not None:
        for name, v in lap.spent.items():
            times[name] = times.get(name, 0.0) + v
    return results


class _Laps:
    """Seconds per stage, each call adding the time since the last to its stage."""

    def __init__(self) -> None:
        self.spent = dict.fromkeys(STAGES, 0.0)
        self.t = time.perf_counter()

    def __call__(self, stage: str) -> None:
        now = time.perf_counter()
        self.spent[stage] += now - self.t
        self.t = now


def _no_lap(stage: str) -> None:
    pass


@dataclass
class OneRun:
    """How a single SIL run ended: the loop's figures, when it fell, its events' log."""

    loop: LoopResult
    fall_time: float | None
    log: list[dict[str, Any]]


def run_one(cfg: RunConfig, recording: Recording, *, status_line: bool = False) -> OneRun:
    """``cfg`` as a SIL run of one lane, each sample's row written whole into
    ``recording``'s arrays (the run directory's memory-mapped file) as soon as it is made,
    so a run cut short by a signal, a full disk or a crash keeps every row before it. A
    stop signal ends it within ONE_RUN_SPAN samples (about a millisecond)."""
    res = LoopResult()
    arrays = recording.arrays
    lanes = _Lanes([cfg], arrays.room(1)[:, None])
    ctrl = _Controllers([cfg])
    clock, next_status = time.perf_counter, 0.0
    t0, cpu0 = clock(), time.process_time()
    try:
        with StopSignals():
            k = 0
            while k < cfg.steps:
                if stop.requested():
                    res.stopped_by = stop.requested()
                    break
                if k == len(lanes.rec):  # the file's next chunk (StorageError: disk full)
                    lanes.rec = arrays.room(k + 1)[:, None]
                k = arrays.rows = lanes.advance(k, min(cfg.steps, len(lanes.rec),
                                                       k + ONE_RUN_SPAN), ctrl)
                if status_line and clock() >= next_status:
                    next_status = clock() + STATUS_EVERY_S
                    print_status(lanes.rec[k - 1, 0], 0)
            else:
                res.completed = True
    except RunError as e:
        res.error = e
    except OSError as e:  # the disk failed under it
        res.error = RunError(f"the run failed: {e}")
    finally:
        res.steps = arrays.rows
        res.wall_s, res.cpu_s = clock() - t0, time.process_time() - cpu0
        if status_line:
            print_status(None, 0)
    fall = float(lanes.fall_t[0]) if lanes.fell[0] else None
    return OneRun(res, fall, lanes.logs[0])


class _Lanes:
    """The lanes' plants: each lane's Plant (its events act on it) and, for the kernels, its
    state and constants as rows of arrays."""

    def __init__(self, cfgs: Sequence[RunConfig], rec: np.ndarray) -> None:
        self.cfgs = cfgs
        self.plants = plants = [Plant(c) for c in cfgs]
        n = len(plants)
        self.rec = rec  # sample-major (k, lane): a sample's rows side by side
        self.y = np.array([p.y for p in plants], dtype=np.float64)
        self.fell = np.zeros(n, np.bool_)
        self.fall_t = np.zeros(n)
        self.c = np.array([p._c for p in plants])
        self.d = np.array([p._dist for p in plants])
        self.sk = np.array([p.sensors.constants() for p in plants])
        self.gyro_lsb = np.array([p.sensors.gyro_lsb for p in plants])
        self.steps = cfgs[0].steps
        self.noise_k0, self.noise = 0, self._noise(0)
        pp = [p.params for p in plants]
        self.period = pp[0].period
        self.sub_h = np.array([q.period / q.substeps for q in pp])
        self.substeps = np.array([q.substeps for q in pp], dtype=np.int64)
        self.fall_pitch = np.array([q.fall_pitch for q in pp])
        self.delay = np.array([q.delay for q in pp], dtype=np.int64)
        self.v_scale = np.array([p._v_bat / DUTY_FULL_SCALE for p in plants])
        self.mask = np.zeros(n, np.uint16)
        self.lost = np.zeros((n, 2), np.int64)
        self.raw = np.zeros((n, 4))
        self.true_enc = np.zeros(n, np.int64)
        self.faulted: set[int] = set()  # lanes with a sensor fault active
        self.logs: list[list[dict[str, Any]]] = []
        self.actions: dict[int, list[tuple[int, list[Callable[[], None]]]]] = {}
        for b, (cfg, plant) in enumerate(zip(cfgs, plants, strict=True)):
            acts, log = schedule.build(cfg, plant, None, "sil")  # type: ignore[arg-type]
            self.logs.append(log)
            for k, calls in acts.items():
                self.actions.setdefault(k, []).append((b, calls))
        self.event_ks = sorted(self.actions)

    def advance(self, k: int, limit: int, ctrl: _Controllers) -> int:
        """Sample k's events, then samples from k on up to ``limit`` (exclusive) in one
        kernel call: to the next event's sample or the end of the noise block, or only
        sample k while a lane has a sensor fault (its fault code is Python). Returns the
        next sample to run."""
        self.events(k)
        if self.faulted:
            self.one_sample(k, ctrl)
            return k + 1
        self._refresh_noise(k)
        i = bisect.bisect_right(self.event_ks, k)
        end = min(limit, self.noise_k0 + self.noise.shape[1] // 3,
                  self.event_ks[i] if i < len(self.event_ks) else limit)
        kernels.run_samples(k, end, self.noise_k0, self.period, self.rec, self.y, self.fell,
                            self.fall_t, self.c, self.d, self.sk, self.gyro_lsb, self.noise,
                            self.sub_h, self.substeps, self.fall_pitch, self.delay,
                            self.v_scale, self.mask, self.lost, self.raw, self.true_enc,
                            ctrl.sens16, ctrl.sens32, ctrl.step_fn, *ctrl.bytes, ctrl.duty,
                            ctrl.flags, ctrl.out)
        return end

    def one_sample(self, k: int, ctrl: _Controllers, lap: Callable[[str], None] = _no_lap
                   ) -> None:
        """Sample k after its events, a stage at a time: the plant, the sensor faults, the
        controllers, their outputs recorded (``lap`` after each: the benchmark's timing)."""
        self.sense_and_integrate(k, ctrl)
        lap("plant")
        self.sensor_faults(k, ctrl)
        lap("faults")
        ctrl.step()
        lap("controllers")
        kernels.record_control(k, self.rec, ctrl.duty, ctrl.flags, ctrl.out)
        lap("record")

    def events(self, k: int) -> None:
        """Sample k's events on their lanes' plants, then those lanes' rows refreshed."""
        for b, calls in self.actions.get(k, ()):
            for call in calls:
                call()
            p = self.plants[b]
            self.c[b], self.d[b] = p._c, p._dist
            self.v_scale[b] = p._v_bat / DUTY_FULL_SCALE
            self.mask[b] = p.faults.mask
            if p.sensors.effects is None:
                self.faulted.discard(b)
            else:
                self.faulted.add(b)

    def _noise(self, k0: int) -> np.ndarray:
        """Each lane's sensor noise for the samples from k0 on, a block of them: (lane,
        3 samples), drawn from the lane's own generator as a single run's Sensors draws it
        (lane-major: filled in place, where stacking into sample-major rows took 2/3 of a
        batch's set-up)."""
        noise = np.empty((len(self.plants), 3 * min(NOISE_BLOCK, self.steps - k0)))
        for p, row in zip(self.plants, noise, strict=True):
            p.sensors.rng.standard_normal(out=row)
        return noise

    def _refresh_noise(self, k: int) -> None:
        """The next block of noise once sample k is past the current one."""
        if 3 * (k - self.noise_k0) == self.noise.shape[1]:
            self.noise_k0, self.noise = k, self._noise(k)

    def sense_and_integrate(self, k: int, ctrl: _Controllers) -> None:
        self._refresh_noise(k)
        kernels.sense_and_integrate(k, self.noise_k0, self.period, self.rec, self.y,
                                    self.fell, self.fall_t, self.c, self.d, self.sk,
                                    self.gyro_lsb, self.noise, self.sub_h, self.substeps,
                                    self.fall_pitch, self.delay, self.v_scale, self.mask,
                                    self.lost, self.raw, self.true_enc, ctrl.sens16,
                                    ctrl.sens32)

    def sensor_faults(self, k: int, ctrl: _Controllers) -> None:
        """The raw values of the lanes with a sensor fault, through Sensors' fault code with
        the state a single run's Sensors would have (the last frame, the last count)."""
        for b in sorted(self.faulted):
            s, r = self.plants[b].sensors, self.rec[:, b]
            s._last = None if k == 0 else SensorFrame(
                int(r[k - 1]["gyro"]), int(r[k - 1]["acc_x"]), int(r[k - 1]["acc_z"]),
                int(r[k - 1]["enc_l"]), int(r[k - 1]["enc_r"]))
            s._true_enc = int(self.raw[b, 3])
            rate, acc_x, acc_z = (float(v) for v in self.raw[b, :3])
            f = s._faulty(rate, acc_x, acc_z, int(self.true_enc[b]), s.effects)
            row = r[k]
            row["gyro"], row["acc_x"], row["acc_z"] = f.gyro, f.acc_x, f.acc_z
            row["enc_l"], row["enc_r"] = f.enc_l, f.enc_r
            ctrl.sens16[b, :3] = f.gyro, f.acc_x, f.acc_z
            ctrl.sens32[b, 2:4] = f.enc_l, f.enc_r
            self.lost[b] = s._lost

    def summary(self, b: int, arrays: np.ndarray) -> dict[str, Any]:
        fall = float(self.fall_t[b]) if self.fell[b] else None
        s = run_figures(arrays, self.cfgs[b], target="sil", fall_time=fall,
                        log=self.logs[b])
        return outcome(s, self.cfgs[b], completed=True, stopped_by=None, error=None)


class _Controllers:
    """B controllers of the host build in one contiguous array, and their I/O rows."""

    def __init__(self, cfgs: Sequence[RunConfig]) -> None:
        self.lib = lib = load_lib()
        abi = Abi()
        lib.hil_core_abi(C.byref(abi))
        n = len(cfgs)
        self.params = [params_for_run(c) for c in cfgs]  # kept alive: the states point at them
        self.state = C.create_string_buffer(abi.ctrl * n)
        base = C.addressof(self.state)
        for i, p in enumerate(self.params):
            lib.hil_ctrl_init(C.c_void_p(base + i * abi.ctrl), C.byref(p))
        self.sensors = (Sensor * n)()
        self.outputs = (Output * n)()
        self._args = (self.state, self.sensors, self.outputs, n)
        # the same step for the span kernel: its address, and the buffers as byte arrays
        self.step_fn = STEP_BATCH(C.cast(lib.hil_ctrl_step_batch, C.c_void_p).value)
        self.bytes = tuple(np.frombuffer(b, dtype=np.uint8)
                           for b in (self.state, self.sensors, self.outputs))
        # numpy views of those bytes as the I/O rows, for the kernels (hil_sensor_t: 3
        # int16, a pad, 2 int32; hil_diag_t: 2 int16 duties, flags and a pad, then float32s)
        raw_s = self.bytes[1].reshape(n, C.sizeof(Sensor))
        self.sens16, self.sens32 = raw_s.view(np.int16), raw_s.view(np.int32)
        raw_o = self.bytes[2].reshape(n, C.sizeof(Output))
        self.duty = raw_o[:, :4].view(np.int16)
        self.flags = raw_o[:, 4]
        self.out = raw_o[:, 8:].view(np.float32)

    def step(self) -> None:
        self.lib.hil_ctrl_step_batch(*self._args)


def warm_up() -> None:
    """Compile the plant's and the lanes' kernels into numba's cache (and build the core's
    host library) now: scripts/bootstrap.sh calls this, so that a fresh clone's first run
    does not pay the first compile (about 2.8 s here)."""
    from hil_bench.config import load_run

    cfgs = [load_run("paper-delay2", duration_s=0.05)]
    run_lanes(cfgs)  # spans: run_samples
    run_lanes(cfgs, {})  # sample by sample (a sensor fault's samples): its three kernels
