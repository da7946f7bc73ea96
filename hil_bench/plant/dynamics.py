"""Equations of motion of the TWPTR with its two motors (docs/model.md).

Generalised coordinates q = [x, theta]: x the axle position (no slip, wheel angle x/r),
theta the body pitch (0 upright, + forward). Euler-Lagrange:

    M(q) q'' + C(q, q') q' + D q' + G(q) = B tau + Q_dist

    M = [[M + 2m + 2 Iw/r^2, M l cos th], [M l cos th, Ip + M l^2]]
    C q' = [-M l sin(th) th'^2, 0],  G = [0, -M g l sin th],  B = [1/r, -1]
    D = [[(b_m + b_w)/r^2, -b_m/r], [-b_m/r, b_m]]

tau is the summed torque of both motors, acting between body and wheels. Q_dist holds the
rider's lean torque on the body and a horizontal push F at the COG: [F, F l cos th + tau_d].

Each motor (per wheel), speed w = x'/r - th' relative to the body, current i:
    series-wound (paper eq. 25-31): tau_w = K i|i|,  L di/dt + R i + K |i| w = V
    permanent magnet:               tau_w = Kt i,    L di/dt + R i + Ke w = V
The H-bridge gives V = duty * V_bat and limits |i| to i_max (di/dt is held at 0 there).

The state vector is y = (x, theta, x', theta', i_left, i_right).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from hil_bench.plant.disturbance import Disturbance, lean_torque_at, push_at
from hil_bench.plant.jit import jit

State = tuple[float, float, float, float, float, float]
Deriv = Callable[[float, State, float, float], State]


@dataclass(frozen=True)
class MechParams:
    M: float
    m: float
    l: float  # noqa: E741 - the paper's symbol
    Ip: float
    Iw: float
    r: float
    g: float
    b_m: float
    b_w: float


@dataclass(frozen=True)
class MotorParams:
    series: bool
    K: float  # series: N m/A^2; pm: torque constant N m/A
    Ke: float  # pm back-EMF constant V s/rad (series uses K)
    R: float
    L: float
    v_bat: float
    i_max: float

    @property
    def torque_at_limit(self) -> float:
        """The summed torque of both motors at the current limit [N m]."""
        return 2.0 * self.K * (self.i_max**2 if self.series else self.i_max)


Constants = tuple[float, float, float, float, float, float, float, float, float, float, float,
                  float, float, float, float, float, float]


def constants(mech: MechParams, motor: MotorParams,
              factor: tuple[float, float] = (1.0, 1.0),
              i_max: tuple[float | None, float | None] = (None, None)) -> Constants:
    """The model's constants, computed once, as the compiled functions take them.
    ``factor`` scales each motor's torque constant and back-EMF (a weak or dead motor);
    ``i_max`` lowers each H-bridge channel's current limit (None: the configured one)."""
    M, l, r, g = mech.M, mech.l, mech.r, mech.g
    m11 = M + 2.0 * mech.m + 2.0 * mech.Iw / (r * r)
    m22 = mech.Ip + M * l * l
    lim_l = motor.i_max if i_max[0] is None else i_max[0]
    lim_r = motor.i_max if i_max[1] is None else i_max[1]
    return (m11, m22, M * l, M * g * l, mech.b_m, mech.b_w / (r * r), r, l,
            1.0 if motor.series else 0.0, motor.K, motor.Ke, motor.R, motor.L, lim_l, lim_r,
            factor[0], factor[1])


@jit
def accel(y: State, vl: float, vr: float, tau_d: float, f: float, c: Constants) -> State:
    """dy/dt at state y with voltages vl, vr, the rider's torque tau_d and a push f."""
    m11, m22, Ml, Mgl, bm, bw_r2, r, l, series, K, Ke, R, L, lim_l, lim_r, kl, kr = c
    th, xd, thd, il, ir = y[1], y[2], y[3], y[4], y[5]
    sn, cs = math.sin(th), math.cos(th)
    w = xd / r - thd
    # kl, kr: 1.0 but for a weak or dead motor (x 1.0 is exact: the same bits without one)
    if series != 0.0:
        tau = K * (kl * (il * abs(il)) + kr * (ir * abs(ir)))
        dil = (vl - R * il - kl * K * abs(il) * w) / L
        dir_ = (vr - R * ir - kr * K * abs(ir) * w) / L
    else:
        tau = K * (kl * il + kr * ir)
        dil = (vl - R * il - kl * Ke * w) / L
        dir_ = (vr - R * ir - kr * Ke * w) / L
    # The driver's current limit: the current may fall back but not grow past i_max.
    if (il >= lim_l and dil > 0.0) or (il <= -lim_l and dil < 0.0):
        dil = 0.0
    if (ir >= lim_r and dir_ > 0.0) or (ir <= -lim_r and dir_ < 0.0):
        dir_ = 0.0
    q1 = Ml * sn * thd * thd - bm * w / r - bw_r2 * xd + tau / r + f
    q2 = Mgl * sn + bm * w - tau + f * l * cs + tau_d
    m12 = Ml * cs
    inv_det = 1.0 / (m11 * m22 - m12 * m12)
    return (xd, thd, (m22 * q1 - m12 * q2) * inv_det, (m11 * q2 - m12 * q1) * inv_det, dil,
            dir_)


@jit
def deriv_at(t: float, y: State, vl: float, vr: float, c: Constants, d: Disturbance) -> State:
    """dy/dt of the plant at time t: accel with the scenario's disturbances."""
    return accel(y, vl, vr, lean_torque_at(t, d), push_at(t, d), c)


def make_deriv(
    mech: MechParams,
    motor: MotorParams,
    tau_dist: Callable[[float], float],
    push: Callable[[float], float],
) -> Callable[[float, State, float, float], State]:
    """dy/dt(t, y, v_left, v_right) with any disturbance callables (for analysis)."""
    c = constants(mech, motor)
    return lambda t, y, vl, vr: accel(y, vl, vr, tau_dist(t), push(t), c)


@jit
def rk4_step(t: float, y: State, h: float, vl: float, vr: float, c: Constants,
             d: Disturbance) -> State:
    """One classic fourth-order Runge-Kutta step of length h (voltages held) of the plant
    (deriv_at), from t."""
    return rk4_from(t, y, h, vl, vr, c, d, lean_torque_at(t, d), push_at(t, d))


@jit
def rk4_from(t: float, y: State, h: float, vl: float, vr: float, c: Constants,
             d: Disturbance, tau0: float, f0: float) -> State:
    """rk4_step given the disturbances at its start t (a sample's first substep starts with
    those its sensors and record already have); the two midpoint stages share theirs.
    Written out per component: the same operations as loops over zip, twice as fast in
    CPython."""
    t_mid, t1 = t + 0.5 * h, t + h
    tau_mid, f_mid = lean_torque_at(t_mid, d), push_at(t_mid, d)
    tau1, f1 = lean_torque_at(t1, d), push_at(t1, d)
    y0, y1, y2, y3, y4, y5 = y
    a0, a1, a2, a3, a4, a5 = accel(y, vl, vr, tau0, f0, c)
    hh = 0.5 * h
    b0, b1, b2, b3, b4, b5 = accel(
        (y0 + hh * a0, y1 + hh * a1, y2 + hh * a2, y3 + hh * a3, y4 + hh * a4, y5 + hh * a5),
        vl, vr, tau_mid, f_mid, c,
    )  # fmt: skip
    c0, c1, c2, c3, c4, c5 = accel(
        (y0 + hh * b0, y1 + hh * b1, y2 + hh * b2, y3 + hh * b3, y4 + hh * b4, y5 + hh * b5),
        vl, vr, tau_mid, f_mid, c,
    )  # fmt: skip
    d0, d1, d2, d3, d4, d5 = accel(
        (y0 + h * c0, y1 + h * c1, y2 + h * c2, y3 + h * c3, y4 + h * c4, y5 + h * c5),
        vl, vr, tau1, f1, c,
    )  # fmt: skip
    h6 = h / 6.0
    return (
        y0 + h6 * (a0 + 2.0 * (b0 + c0) + d0),
        y1 + h6 * (a1 + 2.0 * (b1 + c1) + d1),
        y2 + h6 * (a2 + 2.0 * (b2 + c2) + d2),
        y3 + h6 * (a3 + 2.0 * (b3 + c3) + d3),
        y4 + h6 * (a4 + 2.0 * (b4 + c4) + d4),
        y5 + h6 * (a5 + 2.0 * (b5 + c5) + d5),
    )


@jit
def motor_torque(y: State, c: Constants) -> float:
    """Summed torque of both motors at state y [N m]."""
    series, K, kl, kr = c[8], c[9], c[15], c[16]
    il, ir = y[4], y[5]
    if series != 0.0:
        return K * (kl * (il * abs(il)) + kr * (ir * abs(ir)))
    return K * (kl * il + kr * ir)


@jit
def integrate_substeps(y: State, t0: float, h: float, n: int, vl: float, vr: float,
                       c: Constants, d: Disturbance, fall_pitch: float, tau0: float,
                       f0: float) -> tuple[State, bool, float]:
    """``n`` RK4 substeps of length h from t0 (``tau0``, ``f0``: the disturbances at t0,
    which the caller has): the driver's current limit applied exactly after each, ground
    contact at ``fall_pitch`` ends them. Returns (y, fell, fall time).

    Substep j runs from t = t0 + j h to t + h. That end is not taken as the next substep's
    start: the two differ in the last bit, and every run's bits would move."""
    lim_l, lim_r = c[13], c[14]
    for j in range(n):
        t = t0 + j * h
        if j > 0:
            tau0, f0 = lean_torque_at(t, d), push_at(t, d)
        y = rk4_from(t, y, h, vl, vr, c, d, tau0, f0)
        il, ir = y[4], y[5]
        if abs(il) > lim_l or abs(ir) > lim_r:  # the driver's limit, exactly
            il, ir = max(-lim_l, min(lim_l, il)), max(-lim_r, min(lim_r, ir))
            y = (y[0], y[1], y[2], y[3], il, ir)
        if abs(y[1]) >= fall_pitch:
            # Ground contact: the body lies on the ground, everything stops.
            th = math.copysign(fall_pitch, y[1])
            return (y[0], th, 0.0, 0.0, 0.0, 0.0), True, t0 + (j + 1) * h
    return y, False, 0.0


def mechanical_energy(mech: MechParams, y: State) -> float:
    """Kinetic plus potential energy of the rigid bodies [J] (potential 0 at the axle)."""
    _, th, xd, thd, _, _ = y
    m11 = mech.M + 2.0 * mech.m + 2.0 * mech.Iw / mech.r**2
    m12 = mech.M * mech.l * math.cos(th)
    m22 = mech.Ip + mech.M * mech.l**2
    kinetic = 0.5 * (m11 * xd * xd + 2.0 * m12 * xd * thd + m22 * thd * thd)
    return kinetic + mech.M * mech.g * mech.l * math.cos(th)


def _inverse_mass(mech: MechParams) -> list[list[float]]:
    """The inverse of the mass matrix upright, in (x, theta)."""
    r, M, l = mech.r, mech.M, mech.l
    m11 = M + 2.0 * mech.m + 2.0 * mech.Iw / r**2
    m12 = M * l
    m22 = mech.Ip + M * l * l
    det = m11 * m22 - m12 * m12
    return [[m22 / det, -m12 / det], [-m12 / det, m11 / det]]


def linearise(mech: MechParams) -> tuple[list[list[float]], list[float]]:
    """A, b of the mechanical model about upright at rest, state [x, theta, x', theta'],
    input tau (summed motor torque)."""
    r, M, l = mech.r, mech.M, mech.l
    # M q'' = -D q' + [0, M g l theta] + B tau, solved with the inverse of the 2x2 M.
    inv = _inverse_mass(mech)
    d = [[(mech.b_m + mech.b_w) / r**2, -mech.b_m / r], [-mech.b_m / r, mech.b_m]]
    g_col = [0.0, M * mech.g * l]
    bvec = [1.0 / r, -1.0]
    a = [[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    for i in range(2):
        row = [0.0, inv[i][0] * g_col[0] + inv[i][1] * g_col[1]]
        row += [-(inv[i][0] * d[0][j] + inv[i][1] * d[1][j]) for j in range(2)]
        a.append(row)
    b = [0.0, 0.0] + [inv[i][0] * bvec[0] + inv[i][1] * bvec[1] for i in range(2)]
    return a, b


def push_input(mech: MechParams) -> list[float]:
    """d(state)/dt per newton of a horizontal push at the COG, upright: generalised force
    [F, F l] in (x, theta), state [x, theta, x', theta']."""
    inv = _inverse_mass(mech)
    return [0.0, 0.0] + [inv[i][0] + inv[i][1] * mech.l for i in range(2)]
