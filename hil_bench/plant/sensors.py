"""Sensor models: the firmware only ever sees raw integers, as from real parts.

- Rate gyro about the wheel axis (MPU-6050-like): pitch rate + turn-on bias + white noise,
  scaled to LSB, rounded, clipped to int16.
- Accelerometer on the body, ``height_m`` above the axle: specific force (acceleration minus
  gravity) along the body's forward (x) and up (z) axes, in g, to LSB, rounded, int16.
- Quadrature encoders on the motors: wheel angle relative to the body, floor to counts.

Noise and bias come from one numpy Generator seeded by the scenario, so a seed gives the
same run every time. Active faults (hil_bench.plant.faults) act on the values before they
are rounded; their random draws come from a second Generator of the same seed, so a fault
leaves the sensor noise of the samples around it as it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hil_bench.plant.dynamics import MechParams, State
from hil_bench.plant.faults import SensorEffects
from hil_bench.plant.jit import jit

if TYPE_CHECKING:  # config imports the plant's fault kinds
    from hil_bench.config import RunConfig

STANDARD_G = 9.80665  # what an accelerometer calls 1 g
INT16_MIN, INT16_MAX = -32768, 32767
NOISE_BLOCK = 4096


@dataclass(frozen=True)
class SensorFrame:
    gyro: int
    acc_x: int
    acc_z: int
    enc_l: int
    enc_r: int


@jit
def to_int16(v: float) -> int:
    """Rounded half to even (as Python's round()) and clipped to int16."""
    n = np.rint(v)
    return INT16_MIN if n < INT16_MIN else (INT16_MAX if n > INT16_MAX else int(n))


@jit
def to_int32(n: int) -> int:
    """Wrap like a 32-bit hardware counter."""
    return ((n + 2**31) % 2**32) - 2**31


@jit
def frame_values(rate_dps: float, acc_x: float, acc_z: float, enc: int, gyro_lsb: float,
                 lost_l: int, lost_r: int) -> tuple[int, int, int, int, int]:
    """A fault-free sample's raw integers (SensorFrame's fields) from raw_values' values and
    the edges each encoder lost so far."""
    return (to_int16(rate_dps * gyro_lsb), to_int16(acc_x), to_int16(acc_z),
            to_int32(enc - lost_l), to_int32(enc - lost_r))


class Sensors:
    def __init__(self, run: RunConfig, mech: MechParams) -> None:
        s = run.vehicle.sensors
        self.rng = np.random.default_rng(run.scenario.seed)
        self.gyro_lsb = s.gyro.lsb_per_dps
        self.gyro_noise = s.gyro.noise_dps
        self.gyro_bias = (
            float(self.rng.normal(0.0, s.gyro.bias_std_dps)) if s.gyro.bias_std_dps else 0.0
        )
        self.acc_lsb = s.accel.lsb_per_g
        self.acc_noise = s.accel.noise_g
        self.height = s.accel.height_m
        self.counts_per_rad = s.encoder.cpr / (2.0 * math.pi)
        self.r = mech.r
        self.g = mech.g
        self._noise = np.empty(0)
        self._i = 0
        self.effects: SensorEffects | None = None  # of the active faults (None: none)
        self._fault_rng = np.random.default_rng([run.scenario.seed, 0x46415554])
        self._true_enc = 0  # the encoders' count without lost edges
        self._lost = [0, 0]  # edges lost so far, per encoder
        self._last: SensorFrame | None = None

    def _normals(self) -> tuple[float, float, float]:
        if self._i + 3 > len(self._noise):
            self._noise = self.rng.standard_normal(3 * NOISE_BLOCK)
            self._i = 0
        i = self._i
        self._i = i + 3
        n = self._noise
        return float(n[i]), float(n[i + 1]), float(n[i + 2])

    def constants(self) -> SensorConstants:
        """What raw_values takes of this sensor set."""
        return (self.gyro_bias, self.gyro_noise, self.acc_noise, self.acc_lsb, self.height,
                self.counts_per_rad, self.r, self.g)

    def sample(self, y: State, xdd: float, thdd: float) -> SensorFrame:
        n_g, n_ax, n_az = self._normals()
        rate_dps, acc_x, acc_z, enc = raw_values(y, xdd, thdd, n_g, n_ax, n_az, self.constants())
        if self.effects is not None:
            frame = self._faulty(rate_dps, acc_x, acc_z, enc, self.effects)
        else:
            frame = SensorFrame(*frame_values(rate_dps, acc_x, acc_z, enc, self.gyro_lsb,
                                              self._lost[0], self._lost[1]))
        self._true_enc = enc
        self._last = frame
        return frame

    def _faulty(self, rate_dps: float, acc_x: float, acc_z: float, enc: int,
                e: SensorEffects) -> SensorFrame:
        """The raw values with the active faults' effects (docs/faults.md)."""
        last = self._last
        rate_dps += e.gyro_bias_dps
        if e.gyro_noise_dps:
            rate_dps += e.gyro_noise_dps * float(self._fault_rng.standard_normal())
        gyro = _clip(rate_dps * self.gyro_lsb, e.gyro_full_scale_dps * self.gyro_lsb)
        if e.gyro_stuck and last is not None:
            gyro = last.gyro
        fs = e.accel_full_scale_g * self.acc_lsb
        ax, az = _clip(acc_x, fs), _clip(acc_z, fs)
        if e.accel_stuck and last is not None:
            ax, az = last.acc_x, last.acc_z
        step = enc - self._true_enc  # edges since the last sample
        for i in (0, 1):
            loss = e.edge_loss[i]
            if loss and step:
                lost = abs(step) if loss >= 1.0 else int(self._fault_rng.binomial(abs(step), loss))
                self._lost[i] += lost if step > 0 else -lost
        return SensorFrame(gyro=gyro, acc_x=ax, acc_z=az, enc_l=to_int32(enc - self._lost[0]),
                           enc_r=to_int32(enc - self._lost[1]))


SensorConstants = tuple[float, float, float, float, float, float, float, float]


@jit
def raw_values(y: State, xdd: float, thdd: float, n_g: float, n_ax: float, n_az: float,
               k: SensorConstants) -> tuple[float, float, float, int]:
    """The gyro [deg/s], the accelerometer axes [LSB] before rounding and the encoder count
    at state y with accelerations xdd, thdd and the sample's three standard normals."""
    gyro_bias, gyro_noise, acc_noise, acc_lsb, h, counts_per_rad, r, g = k
    x, th, thd = y[0], y[1], y[3]
    rate_dps = math.degrees(thd) + gyro_bias + gyro_noise * n_g
    # Acceleration of the sensor point p = (x + h sin th, h cos th) in the world (z up).
    sn, cs = math.sin(th), math.cos(th)
    ax = xdd + h * (thdd * cs - thd * thd * sn)
    az = -h * (thdd * sn + thd * thd * cs)
    fx, fz = ax, az + g  # specific force: what the accelerometer measures
    # Body axes: forward x_b = (cos th, -sin th), up z_b = (sin th, cos th).
    f_xb = fx * cs - fz * sn
    f_zb = fx * sn + fz * cs
    acc_x = (f_xb / STANDARD_G + acc_noise * n_ax) * acc_lsb
    acc_z = (f_zb / STANDARD_G + acc_noise * n_az) * acc_lsb
    return rate_dps, acc_x, acc_z, math.floor((x / r - th) * counts_per_rad)


def _clip(v: float, full_scale: float) -> int:
    """Rounded to LSB and clipped to the part's full scale (and to int16)."""
    n = to_int16(v)
    if full_scale < 32767.0:
        lim = round(full_scale)
        n = -lim if n < -lim else (lim if n > lim else n)
    return n
