"""The horizon MPC's fixed-point solver against the exact QP, on the QPs of a real ride.

A ride is a closed-loop SIL run (the sample-by-sample loop, hil_bench.runner.loop, in
lockstep with the host core, recorded in memory): every balancing step gives one QP instance, the
predicted state where the new command acts and the torque box at its motor speed. Random
instances spread the states wider, so that the box binds.
``replay`` solves the instances again with the core's own solver (hil_bench.core.QpSolver:
the same warm start and fixed-point iterations as a control step), with any iteration
count; ``suboptimality`` compares each solution with the exact one
(hil_bench.hmpc.solve_exact) by the first torque and by the cost.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hil_bench import hmpc
from hil_bench.config import RunConfig
from hil_bench.core import QP_ONE, Params, QpSolver
from hil_bench.errors import RunError
from hil_bench.link.protocol import Flag
from hil_bench.params import params_for_run
from hil_bench.plant.plant import Plant
from hil_bench.records import MemoryRecorder, Recording
from hil_bench.runner import schedule
from hil_bench.runner.endpoints import CoreEndpoint
from hil_bench.runner.loop import run_loop
from hil_bench.runner.pacing import Lockstep


@dataclass(frozen=True)
class Instance:
    s: tuple[float, float, float]  # the predicted (theta, x', theta')
    box: tuple[int, int]  # lo, hi in Q12 of u_scale


class _QpTap(CoreEndpoint):
    """The SIL endpoint, keeping the QP of every balancing step until the vehicle falls
    (the core's output of the step holds the predicted state)."""

    def __init__(self, params: Params, plant: Plant) -> None:
        super().__init__(params)
        self.plant, self.solver = plant, QpSolver(params)
        self.instances: list[Instance] = []
        self._fell = False

    def collect(self, k: int, reply_by: float | None) -> dict[str, Any]:
        reply = super().collect(k, reply_by)
        o = self.core.out
        if o.flags & Flag.BALANCING and k > 0 and not self._fell:  # past the start-up
            s = (o.pred_pitch, o.pred_speed, o.pred_rate)
            self.instances.append(Instance(s, self.solver.box(s[1] / self.params.r - s[2])))
        self._fell = self.plant.fell  # the loop has integrated sample k's period by now
        return reply


def ride(run: RunConfig) -> tuple[Params, list[Instance]]:
    """The QP of every balancing step of ``run`` (an hmpc mode) in closed loop."""
    params, plant = params_for_run(run), Plant(run)
    tap = _QpTap(params, plant)
    actions, _ = schedule.build(run, plant, tap, "sil")
    res = run_loop(plant, tap, Lockstep(), Recording(MemoryRecorder(run.steps)), run.steps,
                   actions=actions)
    if res.error is not None:
        raise res.error
    if res.stopped_by is not None:  # a part of a ride would give other figures: none
        raise RunError(f"the ride was stopped by {res.stopped_by} at sample {res.steps}")
    return params, tap.instances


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
