"""Disturbances acting on the body: the rider's lean (paper eq. 32) and a push.

Each is a function of time and a tuple of its parameters, compiled with the plant's loop
(hil_bench.plant.jit); ``lean_torque`` and ``push_force`` give them as callables of t.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from hil_bench.plant.jit import jit

if TYPE_CHECKING:  # config imports the plant's fault kinds
    from hil_bench.config import Lean, Push

LEAN_KINDS = {"none": 0.0, "eq32": 1.0, "step": 2.0}
Disturbance = tuple[float, float, float, float, float, float, float]


def disturbance_params(lean: Lean, gain_nm: float, push: Push) -> Disturbance:
    """(lean kind, lean gain [N m], step time, step angle, push start, push end, push [N])."""
    return (LEAN_KINDS[lean.kind], gain_nm, lean.step_time_s, lean.step_rad, push.time_s,
            push.time_s + push.duration_s, push.force_n if push.duration_s != 0.0 else 0.0)


@jit
def lean_angle_at(t: float, d: Disturbance) -> float:
    """psi(t), the rider's lean angle [rad]."""
    if d[0] == 1.0:
        # psi' = 5 sin(50 t) + 4 cos(20 t), psi(0) = 0, integrated in closed form.
        return 0.1 * (1.0 - math.cos(50.0 * t)) + 0.2 * math.sin(20.0 * t)
    if d[0] == 2.0:
        return d[3] if t >= d[2] else 0.0
    return 0.0


@jit
def lean_torque_at(t: float, d: Disturbance) -> float:
    """Torque on the body from the rider's shifted centre of mass: k sin(psi(t)) [N m]."""
    if d[0] == 0.0 or d[1] == 0.0:
        return 0.0
    return d[1] * math.sin(lean_angle_at(t, d))


@jit
def push_at(t: float, d: Disturbance) -> float:
    """Horizontal force on the body's COG [N]: force_n during [time_s, time_s + duration_s)."""
    if d[6] == 0.0:
        return 0.0
    return d[6] if d[4] <= t < d[5] else 0.0


def lean_torque(lean: Lean, gain_nm: float) -> Callable[[float], float]:
    from hil_bench.config import Push

    d = disturbance_params(lean, gain_nm, Push(force_n=0.0))
    return lambda t: lean_torque_at(t, d)


def push_force(push: Push) -> Callable[[float], float]:
    from hil_bench.config import Lean

    d = disturbance_params(Lean(), 0.0, push)
    return lambda t: push_at(t, d)
