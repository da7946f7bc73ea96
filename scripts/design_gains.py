#!/usr/bin/env python3
"""Design the upper layer's gains (config/controller.toml [mpc]) by discrete LQR.

The MPC chooses the torque by inverse dynamics so that the pitch acceleration follows
theta''_des = -(k_pitch theta + k_rate theta' + k_speed x'). In those coordinates the
linearised vehicle is  theta'' = v,  x'' = a theta + c v  (a, c from the model of
config/vehicle.toml), a plant the LQR can shape directly. The weights are the sizes we
accept for each quantity (Bryson's rule). Prints the gains and
the delay margin: how many samples of unmodelled input delay the loop takes.
"""

from __future__ import annotations

import argparse

import numpy as np
import scipy.linalg as sl

from hil_bench.config import load_run
from hil_bench.plant.dynamics import linearise
from hil_bench.plant.plant import PlantParams


def design(theta_max: float, rate_max: float, speed_max: float, accel_max: float,
           period: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a_lin, b_lin = linearise(PlantParams.from_run(load_run("paper-nodelay")).mech)
    a_lin, b_lin = np.array(a_lin), np.array(b_lin)
    a = a_lin[2, 1] - b_lin[2] * a_lin[3, 1] / b_lin[3]
    c = b_lin[2] / b_lin[3]
    az = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [a, 0.0, 0.0]])  # z = [th, th', x']
    bz = np.array([[0.0], [1.0], [c]])
    blk = sl.expm(np.block([[az, bz], [np.zeros((1, 4))]]) * period)
    ad, bd = blk[:3, :3], blk[:3, 3:]
    q = np.diag([1 / theta_max**2, 1 / rate_max**2, 1 / speed_max**2])
    r = np.array([[1 / accel_max**2]])
    p = sl.solve_discrete_are(ad, bd, q, r)
    k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
    return k.ravel(), ad, bd


def radius_with_delay(k: np.ndarray, ad: np.ndarray, bd: np.ndarray, delay: int) -> float:
    """Largest closed-loop pole magnitude when the command acts `delay` samples late."""
    n = 3 + delay
    acl = np.zeros((n, n))
    if delay == 0:
        acl[:3, :3] = ad - bd @ k[None, :]
    else:
        acl[:3, :3] = ad
        acl[:3, n - 1] = bd[:, 0]
        acl[3, :3] = -k
        for i in range(1, delay):
            acl[3 + i, 2 + i] = 1.0
    return float(max(abs(np.linalg.eigvals(acl))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--theta-max-deg", type=float, default=2.0)
    ap.add_argument("--rate-max", type=float, default=0.2, help="rad/s")
    ap.add_argument("--speed-max", type=float, default=0.5, help="m/s")
    ap.add_argument("--accel-max", type=float, default=5.0, help="rad/s^2")
    args = ap.parse_args()
    k, ad, bd = design(np.radians(args.theta_max_deg), args.rate_max, args.speed_max,
                       args.accel_max)
    print(f"k_pitch = {k[0]:.1f}\nk_rate = {k[1]:.1f}\nk_speed = {k[2]:.1f}")
    stable = [d for d in range(30) if radius_with_delay(k, ad, bd, d) < 1.0]
    margin = next(d for d in range(30) if d not in stable) - 1
    print(f"stays stable with up to {margin} samples ({margin * 10} ms) of unmodelled input "
          f"delay (linear model, ideal sensing)")


if __name__ == "__main__":
    main()
