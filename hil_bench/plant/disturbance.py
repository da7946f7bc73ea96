"""Disturbances acting on the body: the rider's lean (paper eq. 32) and a push."""

from __future__ import annotations

import math
from collections.abc import Callable

from hil_bench.config import Lean, Push


def lean_angle(lean: Lean) -> Callable[[float], float]:
    """psi(t), the rider's lean angle [rad]."""
    if lean.kind == "eq32":
        # psi' = 5 sin(50 t) + 4 cos(20 t), psi(0) = 0, integrated in closed form.
        return lambda t: 0.1 * (1.0 - math.cos(50.0 * t)) + 0.2 * math.sin(20.0 * t)
    if lean.kind == "step":
        t0, a = lean.step_time_s, lean.step_rad
        return lambda t: a if t >= t0 else 0.0
    return lambda t: 0.0


def lean_torque(lean: Lean, gain_nm: float) -> Callable[[float], float]:
    """Torque on the body from the rider's shifted centre of mass: k sin(psi(t)) [N m]."""
    if lean.kind == "none" or gain_nm == 0.0:
        return lambda t: 0.0
    psi = lean_angle(lean)
    return lambda t: gain_nm * math.sin(psi(t))


def push_force(push: Push) -> Callable[[float], float]:
    """Horizontal force on the body's COG [N]: force_n during [time_s, time_s + duration_s)."""
    if push.force_n == 0.0 or push.duration_s == 0.0:
        return lambda t: 0.0
    t0, t1, f = push.time_s, push.time_s + push.duration_s, push.force_n
    return lambda t: f if t0 <= t < t1 else 0.0
