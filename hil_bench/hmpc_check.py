"""The horizon MPC's fixed-point solver against the exact QP, on the QPs of a real ride.

A ride is a closed-loop SIL run of the host core and the plant (no recorder): every step
gives one QP instance, the predicted state where the new command acts and the torque box
at its motor speed. Random instances spread the states wider, so that the box binds.
``replay`` solves the instances again with the core's own solver (hil_bench.core.QpSolver:
the same warm start and fixed-point iterations as a control step), with any iteration
count; ``suboptimality`` compares each solution with the exact one
(hil_bench.hmpc.solve_exact) by the first torque and by the cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil_bench import hmpc
from hil_bench.config import RunConfig
from hil_bench.core import QP_ONE, Core, Params, QpSolver, params_for_run
from hil_bench.link.protocol import Flag
from hil_bench.plant.plant import Plant


@dataclass(frozen=True)
class Instance:
    s: tuple[float, float, float]  # the predicted (theta, x', theta')
    box: tuple[int, int]  # lo, hi in Q12 of u_scale


def ride(run: RunConfig) -> tuple[Params, list[Instance]]:
    """The QP of every balancing step of ``run`` (an hmpc mode) in closed loop."""
    params = params_for_run(run)
    core, plant, solver = Core(params), Plant(run), QpSolver(params)
    out: list[Instance] = []
    for k in range(run.steps):
        o = core.step(plant.sense())
        s = (o.pred_pitch, o.pred_speed, o.pred_rate)
        if o.flags & Flag.BALANCING and k > 0:  # past the first sample's start-up
            out.append(Instance(s, solver.box(s[1] / params.r - s[2])))
        plant.advance(o.duty[0], o.duty[1])
        if plant.fell:
            break
    return params, out


# The spread of the random QPs: pitch, axle speed, pitch rate, motor speed (wide enough
# that the box binds in about half of them).
RANDOM_SPREAD = {"pitch": 0.2, "speed": 2.0, "rate": 1.0, "motor_speed": 25.0}


def random_instances(params: Params, n: int, seed: int = 1) -> list[Instance]:
    """``n`` QPs from states and motor speeds drawn uniformly within RANDOM_SPREAD."""
    rng, solver, r = np.random.default_rng(seed), QpSolver(params), RANDOM_SPREAD
    out = []
    for _ in range(n):
        s = (rng.uniform(-r["pitch"], r["pitch"]), rng.uniform(-r["speed"], r["speed"]),
             rng.uniform(-r["rate"], r["rate"]))
        out.append(Instance(s, solver.box(rng.uniform(-r["motor_speed"], r["motor_speed"]))))
    return out


def replay(params: Params, instances: list[Instance], iterations: int,
           warm: bool = True) -> np.ndarray:
    """The core solver's plans (in units of u_scale) for the instances in order, each
    warm-started from the one before (``warm``) or from 0."""
    solver = QpSolver(params)
    plans = [solver.solve(i.s, 0.0, i.box, iterations, warm) for i in instances]
    return np.array(plans, dtype=float) / QP_ONE


def exact(design: hmpc.QpDesign, instances: list[Instance]) -> np.ndarray:
    return np.array([hmpc.solve_exact(design, np.array(i.s), 0.0, i.box[0] / QP_ONE,
                                      i.box[1] / QP_ONE) for i in instances])


def suboptimality(design: hmpc.QpDesign, instances: list[Instance], plans: np.ndarray,
                  best: np.ndarray) -> dict[str, float]:
    """The first torque's error [N m] and the cost's relative excess (J - J*) / |J*| over
    the instances: medians and maxima; ``active`` the share of instances whose exact plan
    has a block on the box, ``active_first`` whose first torque is."""
    du = np.abs(plans[:, 0] - best[:, 0]) * design.u_scale
    gap = []
    for inst, w, w_best in zip(instances, plans, best, strict=True):
        s = np.array(inst.s)
        j, j_best = design.cost(w, s), design.cost(w_best, s)
        gap.append((j - j_best) / max(abs(j_best), 1e-12))
    lo = np.array([i.box[0] for i in instances])[:, None] / QP_ONE
    hi = np.array([i.box[1] for i in instances])[:, None] / QP_ONE
    on_box = (np.abs(best - lo) < 1e-6) | (np.abs(best - hi) < 1e-6)
    return {"du_p50_nm": float(np.median(du)), "du_max_nm": float(du.max()),
            "gap_p50": float(np.median(gap)), "gap_max": float(np.max(gap)),
            "active": float(on_box.any(axis=1).mean()),
            "active_first": float(on_box[:, 0].mean()), "instances": len(instances)}
