"""The plant a run steps: dynamics, motor delay line, H-bridge, sensors, ground contact.

Timing (the same for SIL and HIL, docs/model.md): sample k is taken at t_k = k T from the
state at t_k; the duty computed from it acts from t_(k+1+d) for one period (zero-order
hold), one period of computation latency plus d periods of motor response delay.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

from hil_bench.link.protocol import DUTY_FULL_SCALE
from hil_bench.plant.disturbance import disturbance_params, lean_torque_at, push_at
from hil_bench.plant.dynamics import (
    MechParams,
    MotorParams,
    State,
    constants,
    deriv_at,
    integrate_substeps,
    motor_torque,
)
from hil_bench.plant.faults import ActiveFaults, FaultSpec
from hil_bench.plant.sensors import SensorFrame, Sensors, frame_values, raw_values

if TYPE_CHECKING:  # config imports the plant's fault kinds
    from hil_bench.config import RunConfig


@dataclass(frozen=True)
class PlantParams:
    mech: MechParams
    motor: MotorParams
    period: float
    substeps: int
    delay: int
    fall_pitch: float  # rad

    @staticmethod
    def from_run(run: RunConfig) -> PlantParams:
        v, mm = run.vehicle, run.scenario.mismatch
        b = v.body
        mech = MechParams(
            M=b.M * mm.mass,
            m=b.m,
            l=b.l * mm.cog_height,
            Ip=b.Ip * mm.pitch_inertia,
            Iw=b.Iw,
            r=b.r,
            g=b.g,
            b_m=v.friction.b_m,
            b_w=v.friction.b_w,
        )
        return PlantParams(
            mech=mech,
            motor=motor_params(run),
            period=1.0 / v.sampling.rate_hz,
            substeps=v.sampling.substeps,
            delay=run.scenario.delay,
            fall_pitch=math.radians(v.limits.fall_pitch_deg),
        )


def motor_params(run: RunConfig) -> MotorParams:
    m, d = run.vehicle.motor, run.vehicle.driver
    series = m.type == "series"
    return MotorParams(
        series=series,
        K=m.series_K if series else m.pm_Kt,
        Ke=m.pm_Ke,
        R=m.R,
        L=m.L,
        v_bat=d.v_bat,
        i_max=d.i_max,
    )


class Plant:
    """Step with ``sense()`` at t_k, then ``integrate()`` to t_(k+1) and ``queue(duty_l,
    duty_r)`` (the loop's order), or ``advance`` for both."""

    def __init__(self, run: RunConfig) -> None:
        self.params = pp = PlantParams.from_run(run)
        sc = run.scenario
        self._dist = disturbance_params(sc.lean, run.vehicle.rider.lean_torque_nm, sc.push)
        self._c = constants(pp.mech, pp.motor)
        self.sensors = Sensors(run, pp.mech)
        self.faults = ActiveFaults()
        self._v_bat = pp.motor.v_bat
        ini = run.scenario.initial
        self.y: State = (
            0.0,
            math.radians(ini.pitch_deg),
            0.0,
            math.radians(ini.rate_dps),
            0.0,
            0.0,
        )
        self.k = 0
        self.t = 0.0
        self.fell = False
        self.fall_time: float | None = None
        # Duties issued but not yet acting: 1 period of latency + d of motor delay (the
        # one queued at the end of period k acts in period k + 1 + d).
        self._pending: deque[tuple[int, int]] = deque([(0, 0)] * (1 + pp.delay))
        self.duty_acting: tuple[int, int] = (0, 0)
        self._warm_up()

    _warm = False  # the numba functions are compiled (or loaded) in this process

    def _warm_up(self) -> None:
        """Compile (or load) the numba functions now, not in the first step of a real-time
        run, where it would take hundreds of milliseconds (no state changes here); once a
        process."""
        if Plant._warm:
            return
        Plant._warm = True
        integrate_substeps(self.y, 0.0, 1.0, 0, 0.0, 0.0, self._c, self._dist,
                           self.params.fall_pitch, 0.0, 0.0)
        deriv_at(0.0, self.y, 0.0, 0.0, self._c, self._dist)
        lean_torque_at(0.0, self._dist), push_at(0.0, self._dist)
        motor_torque(self.y, self._c)
        raw_values(self.y, 0.0, 0.0, 0.0, 0.0, 0.0, self.sensors.constants())
        frame_values(0.0, 0.0, 0.0, 0, 1.0, 0, 0)

    # --- what a scenario's events change (hil_bench.runner.schedule) --------------------

    def start_fault(self, f: FaultSpec) -> None:
        self.faults.start(f)
        self._apply_faults()

    def end_fault(self, f: FaultSpec) -> None:
        self.faults.end(f)
        self._apply_faults()

    def _apply_faults(self) -> None:
        s, m, pp = self.faults.sensor, self.faults.motor, self.params
        self.sensors.effects = s if s.any else None
        self._c = constants(pp.mech, pp.motor, m.factor, m.i_max)
        self._v_bat = pp.motor.v_bat if m.v_bat is None else m.v_bat

    def set_push(self, start_s: float, end_s: float, force_n: float) -> None:
        """The push acting from now on: force_n on the COG over [start_s, end_s)."""
        self._dist = self._dist[:4] + (float(start_s), float(end_s), float(force_n))

    def accelerations(self) -> tuple[float, float]:
        """x'' and theta'' at the current state (they do not depend on the voltage)."""
        d = deriv_at(self.t, self.y, 0.0, 0.0, self._c, self._dist)
        return d[2], d[3]

    def sense(self) -> SensorFrame:
        """Raw sensor values at t_k."""
        xdd, thdd = (0.0, 0.0) if self.fell else self.accelerations()
        return self.sensors.sample(self.y, xdd, thdd)

    def advance(self, duty_l: int, duty_r: int) -> None:
        """Queue the duty computed from sample k and integrate over [t_k, t_(k+1))."""
        self.integrate()
        self.queue(duty_l, duty_r)

    def queue(self, duty_l: int, duty_r: int) -> None:
        """The duty computed from the latest sample: it acts after the pending ones."""
        self._pending.append((duty_l, duty_r))

    def integrate(self) -> None:
        """Integrate over [t_k, t_(k+1)) with the duty due now (issued 1 + d samples ago).

        The loop (hil_bench.runner.loop) calls this while the controller computes, then
        queue() when the reply comes; advance() does both, for a plant stepped without the
        loop (the plant's benchmark, tests). Both give the timing rule of the module
        docstring."""
        self.duty_acting = self._pending.popleft()
        pp = self.params
        scale = self._v_bat / DUTY_FULL_SCALE
        vl, vr = self.duty_acting[0] * scale, self.duty_acting[1] * scale
        h = pp.period / pp.substeps
        t0 = self.k * pp.period
        y = self.y
        if not self.fell:
            y, fell, fall_time = integrate_substeps(y, t0, h, pp.substeps, vl, vr, self._c,
                                                    self._dist, pp.fall_pitch,
                                                    lean_torque_at(t0, self._dist),
                                                    push_at(t0, self._dist))
            if fell:
                self.fell, self.fall_time = True, fall_time
        self.y = y
        self.k += 1
        self.t = self.k * pp.period

    # --- values for recording ---------------------------------------------------------

    def columns(self) -> dict[str, float]:
        """The plant's recorded columns (records.COLUMNS) at the current time."""
        x, pitch, speed, rate, il, ir = self.y
        return {"x": x, "pitch": pitch, "speed": speed, "pitch_rate": rate, "i_l": il,
                "i_r": ir, "motor_torque": self.motor_torque(), "lean_torque": self.lean_torque(),
                "push_force": self.push_force(), "active_faults": self.faults.mask}

    def motor_torque(self) -> float:
        """Summed torque of both motors at the current state [N m]."""
        return motor_torque(self.y, self._c)

    def lean_torque(self) -> float:
        return lean_torque_at(self.t, self._dist)

    def push_force(self) -> float:
        return push_at(self.t, self._dist)
