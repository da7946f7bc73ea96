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


def make_deriv(
    mech: MechParams,
    motor: MotorParams,
    tau_dist: Callable[[float], float],
    push: Callable[[float], float],
) -> Callable[[float, State, float, float], State]:
    """dy/dt(t, y, v_left, v_right) with every constant bound as a local, for speed."""
    M, l, r, g = mech.M, mech.l, mech.r, mech.g
    m11 = M + 2.0 * mech.m + 2.0 * mech.Iw / (r * r)
    m22 = mech.Ip + M * l * l
    Ml, Mgl = M * l, M * g * l
    bm, bw_r2 = mech.b_m, mech.b_w / (r * r)
    series, K, Ke, R, L, i_max = motor.series, motor.K, motor.Ke, motor.R, motor.L, motor.i_max
    sin, cos = math.sin, math.cos

    def deriv(t: float, y: State, vl: float, vr: float) -> State:
        _, th, xd, thd, il, ir = y
        sn, cs = sin(th), cos(th)
        w = xd / r - thd
        if series:
            tau = K * (il * abs(il) + ir * abs(ir))
            dil = (vl - R * il - K * abs(il) * w) / L
            dir_ = (vr - R * ir - K * abs(ir) * w) / L
        else:
            tau = K * (il + ir)
            dil = (vl - R * il - Ke * w) / L
            dir_ = (vr - R * ir - Ke * w) / L
        # The driver's current limit: the current may fall back but not grow past i_max.
        if (il >= i_max and dil > 0.0) or (il <= -i_max and dil < 0.0):
            dil = 0.0
        if (ir >= i_max and dir_ > 0.0) or (ir <= -i_max and dir_ < 0.0):
            dir_ = 0.0
        f = push(t)
        q1 = Ml * sn * thd * thd - bm * w / r - bw_r2 * xd + tau / r + f
        q2 = Mgl * sn + bm * w - tau + f * l * cs + tau_dist(t)
        m12 = Ml * cs
        inv_det = 1.0 / (m11 * m22 - m12 * m12)
        return (
            xd,
            thd,
            (m22 * q1 - m12 * q2) * inv_det,
            (m11 * q2 - m12 * q1) * inv_det,
            dil,
            dir_,
        )

    return deriv


def rk4_step(deriv: Deriv, t: float, y: State, h: float, vl: float, vr: float) -> State:
    """One classic fourth-order Runge-Kutta step of length h (voltages held). Written out
    per component: twice as fast in CPython as loops over zip, the same operations."""
    y0, y1, y2, y3, y4, y5 = y
    a0, a1, a2, a3, a4, a5 = deriv(t, y, vl, vr)
    hh = 0.5 * h
    b0, b1, b2, b3, b4, b5 = deriv(
        t + hh,
        (y0 + hh * a0, y1 + hh * a1, y2 + hh * a2, y3 + hh * a3, y4 + hh * a4, y5 + hh * a5),
        vl,
        vr,
    )
    c0, c1, c2, c3, c4, c5 = deriv(
        t + hh,
        (y0 + hh * b0, y1 + hh * b1, y2 + hh * b2, y3 + hh * b3, y4 + hh * b4, y5 + hh * b5),
        vl,
        vr,
    )
    d0, d1, d2, d3, d4, d5 = deriv(
        t + h, (y0 + h * c0, y1 + h * c1, y2 + h * c2, y3 + h * c3, y4 + h * c4, y5 + h * c5),
        vl, vr,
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


def mechanical_energy(mech: MechParams, y: State) -> float:
    """Kinetic plus potential energy of the rigid bodies [J] (potential 0 at the axle)."""
    _, th, xd, thd, _, _ = y
    m11 = mech.M + 2.0 * mech.m + 2.0 * mech.Iw / mech.r**2
    m12 = mech.M * mech.l * math.cos(th)
    m22 = mech.Ip + mech.M * mech.l**2
    kinetic = 0.5 * (m11 * xd * xd + 2.0 * m12 * xd * thd + m22 * thd * thd)
    return kinetic + mech.M * mech.g * mech.l * math.cos(th)


def linearise(mech: MechParams) -> tuple[list[list[float]], list[float]]:
    """A, b of the mechanical model about upright at rest, state [x, theta, x', theta'],
    input tau (summed motor torque)."""
    r, M, l = mech.r, mech.M, mech.l
    m11 = M + 2.0 * mech.m + 2.0 * mech.Iw / r**2
    m12 = M * l
    m22 = mech.Ip + M * l * l
    det = m11 * m22 - m12 * m12
    # M q'' = -D q' + [0, M g l theta] + B tau, solved with the inverse of the 2x2 M.
    inv = [[m22 / det, -m12 / det], [-m12 / det, m11 / det]]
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
