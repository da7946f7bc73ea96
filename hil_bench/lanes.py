"""Many SIL runs stepped together: B lanes through one loop, the controllers in one C call.

A lane is one run's configuration. Per sample, one compiled kernel takes every lane's
sensors and plant step (hil_bench.plant.lanes), one call of the core's
``hil_ctrl_step_batch`` steps every lane's controller, and a second kernel records the
controllers' outputs into the lanes' preallocated rows. Each lane is set up by the same
code as a single run (Plant, Sensors, params_for_run) and keeps its own generator, so its
record and summary equal the single run's to the bit (tests/test_lanes.py).

Lanes run what a scenario's settings say; scenario events (faults, pushes, link events)
are not yet lanes' business: ``supported`` says which configurations lanes take, and
callers run the others one by one.
"""

from __future__ import annotations

import ctypes as C
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hil_bench.config import RunConfig
from hil_bench.core import Abi, Output, Sensor, load_lib
from hil_bench.link.protocol import DUTY_FULL_SCALE
from hil_bench.params import params_for_run
from hil_bench.plant import lanes as kernels
from hil_bench.plant.plant import Plant
from hil_bench.records import DTYPE
from hil_bench.runner.summary import summarize


def supported(cfg: RunConfig) -> bool:
    """Lanes take a configuration without scenario events."""
    return not cfg.scenario.events


@dataclass
class LaneResult:
    arrays: np.ndarray  # records.DTYPE, one row per sample
    summary: dict


class _Controllers:
    """B controllers of the host build in one contiguous array, and their I/O rows."""

    def __init__(self, cfgs: Sequence[RunConfig]) -> None:
        self.lib = lib = load_lib()
        abi = Abi()
        lib.hil_core_abi(C.byref(abi))
        n = len(cfgs)
        self.params = [params_for_run(c) for c in cfgs]  # kept alive: each state points at its own
        self.state = C.create_string_buffer(abi.ctrl * n)
        base = C.addressof(self.state)
        for i, p in enumerate(self.params):
            lib.hil_ctrl_init(C.c_void_p(base + i * abi.ctrl), C.byref(p))
        self.sensors = (Sensor * n)()
        self.outputs = (Output * n)()
        self.n = n
        lib.hil_ctrl_step_batch.argtypes = [C.c_void_p, C.c_void_p, C.c_void_p, C.c_uint16]
        self._args = (self.state, self.sensors, self.outputs, n)
        # numpy views of the I/O rows for the kernels (hil_sensor_t: 16 bytes,
        # hil_diag_t: 2 duties, flags and pad, then float32s)
        raw_s = np.frombuffer(self.sensors, dtype=np.uint8).reshape(n, C.sizeof(Sensor))
        self.sens16, self.sens32 = raw_s.view(np.int16), raw_s.view(np.int32)
        raw_o = np.frombuffer(self.outputs, dtype=np.uint8).reshape(n, C.sizeof(Output))
        self.duty = raw_o[:, :4].view(np.int16)
        self.flags = raw_o[:, 4]
        self.out = raw_o[:, 8:].view(np.float32)

    def step(self) -> None:
        self.lib.hil_ctrl_step_batch(*self._args)


def run_lanes(cfgs: Sequence[RunConfig], times: dict[str, float] | None = None
              ) -> list[LaneResult]:
    """Every configuration of ``cfgs`` (the same rate and number of steps; ``supported``)
    as a SIL run, all at once. ``times`` gets the seconds of each stage (set-up, plant,
    controllers, record, summaries), for the benchmark."""
    if not cfgs:
        return []
    steps, period = cfgs[0].steps, 1.0 / cfgs[0].vehicle.sampling.rate_hz
    for c in cfgs:
        if c.steps != steps or 1.0 / c.vehicle.sampling.rate_hz != period:
            raise ValueError("lanes of one batch share their rate and their number of steps")
        if not supported(c):
            raise ValueError(f"{c.name}: scenario events do not run in lanes")
    clock = time.perf_counter
    t0 = clock()
    plants = [Plant(c) for c in cfgs]
    st = _State(plants, steps)
    ctrl = _Controllers(cfgs)
    rec = np.zeros((len(cfgs), steps), DTYPE)
    spent = [clock() - t0, 0.0, 0.0, 0.0]
    for k in range(steps):
        t1 = clock()
        kernels.sense_and_integrate(k, period, rec, st.y, st.fell, st.fall_t, st.c, st.d,
                                    st.sk, st.gyro_lsb, st.noise, st.sub_h, st.substeps,
                                    st.fall_pitch, st.delay, st.v_scale, ctrl.sens16,
                                    ctrl.sens32)
        t2 = clock()
        ctrl.step()
        t3 = clock()
        kernels.record_control(k, rec, ctrl.duty, ctrl.flags, ctrl.out)
        t4 = clock()
        spent[1] += t2 - t1
        spent[2] += t3 - t2
        spent[3] += t4 - t3
    t5 = clock()
    results = []
    for b, cfg in enumerate(cfgs):
        fall = float(st.fall_t[b]) if st.fell[b] else None
        summary = summarize(rec[b], cfg, target="sil", fall_time=fall)
        summary.update(completed=True, stopped_by=None, error=None)
        results.append(LaneResult(rec[b], summary))
    if times is not None:
        for name, v in zip(("setup", "plant", "controllers", "record"), spent, strict=True):
            times[name] = times.get(name, 0.0) + v
        times["summaries"] = times.get("summaries", 0.0) + clock() - t5
    return results


class _State:
    """The lanes' plant state and constants as arrays, from each lane's Plant."""

    def __init__(self, plants: list[Plant], steps: int) -> None:
        n = len(plants)
        self.y = np.array([p.y for p in plants], dtype=np.float64)
        self.fell = np.zeros(n, np.bool_)
        self.fall_t = np.zeros(n)
        self.c = np.array([p._c for p in plants])
        self.d = np.array([p._dist for p in plants])
        self.sk = np.array([p.sensors.constants() for p in plants])
        self.gyro_lsb = np.array([p.sensors.gyro_lsb for p in plants])
        self.noise = np.stack([_noise(p, steps) for p in plants])
        pp = [p.params for p in plants]
        self.sub_h = np.array([q.period / q.substeps for q in pp])
        self.substeps = np.array([q.substeps for q in pp], dtype=np.int64)
        self.fall_pitch = np.array([q.fall_pitch for q in pp])
        self.delay = np.array([q.delay for q in pp], dtype=np.int64)
        self.v_scale = np.array([q.motor.v_bat / DUTY_FULL_SCALE for q in pp])


def _noise(p: Plant, steps: int) -> np.ndarray:
    """The 3 normals per sample the lane's Sensors would draw: the same generator after the
    same draws gives the same numbers, and numpy's normals do not depend on how many are
    drawn at once (Sensors draws blocks of 3 x 4096)."""
    return p.sensors.rng.standard_normal(3 * steps)
