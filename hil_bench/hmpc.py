"""The horizon MPC's QP, designed offline from config/ (modes hmpc and hmpc+tdc).

The core solves, every step, a condensed QP over the summed torque of the horizon's input
blocks (firmware/core/hil_qp.c). Everything that needs a factorisation or an eigenvalue
is done here, once, in float64, and handed to the core in ``hil_params_t.qp``:

- the model: the controller's own (the vehicle's nominal parameters) linearised upright,
  in s = (theta, x', theta'), discretised at T with the torque held over a period;
- the cost: the LQR weights of controller.toml's [hmpc] on s and on the pitch acceleration
  theta'' = a3 s + b3 tau (the weights the [mpc] gains are designed with), the terminal
  cost from the discrete Riccati equation, so that with no limit active over a horizon of
  one-sample blocks the first torque is the LQR's;
- condensed over the horizon with the blocks' torques as the decision, scaled by the
  torque at the current limit: H, F (gradient H w + F s), L and mu (H's extreme
  eigenvalues), M = I - H / L in Q15, the momentum beta = (sqrt L - sqrt mu) /
  (sqrt L + sqrt mu) in Q15.

``solve_exact`` gives the QP's exact solution (bounded-variable least squares, scipy), the
reference the fixed-point solver is measured against (docs/controller.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sl
from scipy.optimize import lsq_linear

from hil_bench.config import ConfigError, Hmpc
from hil_bench.core import MOTOR_SERIES, QP_ONE
from hil_bench.plant.dynamics import MechParams, MotorParams, linearise

Q15 = 32768
STATE = (1, 2, 3)  # (theta, x', theta') in the plant's [x, theta, x', theta']


@dataclass(frozen=True)
class QpDesign:
    """The condensed QP in units of u_scale: minimise 1/2 w'Hw + (F s - c H 1)'w."""

    h: np.ndarray  # (n, n)
    f: np.ndarray  # (n, 3)
    lipschitz: float  # L: H's largest eigenvalue
    mu: float  # H's smallest
    u_scale: float  # summed torque of w = 1 [N m]: the current limit's
    blocks: tuple[int, ...]
    iterations: int
    lqr_gain: np.ndarray  # (3,): tau = -K s, the infinite-horizon LQR of the same cost

    @property
    def m_q15(self) -> np.ndarray:
        m = np.eye(len(self.blocks)) - self.h / self.lipschitz
        return np.clip(np.rint(m * Q15), -Q15, Q15 - 1).astype(np.int16)

    @property
    def beta_q15(self) -> int:
        sl_, sm = np.sqrt(self.lipschitz), np.sqrt(self.mu)
        return int(np.rint((sl_ - sm) / (sl_ + sm) * Q15))

    @property
    def next_block(self) -> list[int]:
        """For each block, the block that held the sample after its first in the last plan
        (the warm start's shift by one sample); the last block keeps its own."""
        starts = np.cumsum((0,) + self.blocks[:-1])
        owner = np.repeat(np.arange(len(self.blocks)), self.blocks)
        return [int(owner[min(s + 1, len(owner) - 1)]) for s in starts]

    def linear_term(self, s: np.ndarray, c: float = 0.0) -> np.ndarray:
        """F s - c H 1: the cost's linear part for the state s and TDC's share c."""
        return self.f @ s - c * self.h.sum(axis=1)

    def cost(self, w: np.ndarray, s: np.ndarray, c: float = 0.0) -> float:
        return float(0.5 * w @ self.h @ w + self.linear_term(s, c) @ w)


def linear_model(params: Any) -> tuple[np.ndarray, np.ndarray]:
    """A, B of ds/dt = A s + B tau for the controller's model (``params``: hil_params_t's
    fields), about upright at rest."""
    mech = MechParams(M=params.M, m=params.m, l=params.l, Ip=params.Ip, Iw=params.Iw,
                      r=params.r, g=params.g, b_m=params.b_m, b_w=params.b_w)
    a4, b4 = linearise(mech)
    return np.array(a4)[np.ix_(STATE, STATE)], np.array(b4)[list(STATE)]


def discretise(a: np.ndarray, b: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold: the torque constant over a period."""
    n = len(b)
    blk = sl.expm(np.block([[a, b[:, None]], [np.zeros((1, n + 1))]]) * period)
    return blk[:n, :n], blk[:n, n]


def stage_cost(a: np.ndarray, b: np.ndarray, w: Hmpc) -> tuple[np.ndarray, np.ndarray, float]:
    """Q, N, R of s'Qs + 2 s'N tau + R tau^2: Bryson's weights on the state and on the pitch
    acceleration a3 s + b3 tau."""
    q = np.diag([1 / np.radians(w.pitch_deg) ** 2, 1 / w.speed**2, 1 / w.rate**2])
    r = 1 / w.accel**2
    return q + r * np.outer(a[2], a[2]), r * a[2] * b[2], r * b[2] ** 2


def condense(ad: np.ndarray, bd: np.ndarray, q: np.ndarray, n_: np.ndarray, r: float,
             p: np.ndarray, blocks: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """H, F of the cost over the horizon as a function of the blocks' torques and s0:
    J = 1/2 u'Hu + s0'F'u + const, the states x_j = Ad^j s0 + sum_i Ad^(j-1-i) Bd u_i."""
    steps, ns = sum(blocks), len(bd)
    powers = [np.linalg.matrix_power(ad, j) for j in range(steps + 1)]
    phi = np.vstack(powers)  # x_j = phi_j s0 + gam_j u
    gam = np.zeros(((steps + 1) * ns, steps))
    for j in range(1, steps + 1):
        for i in range(j):
            gam[j * ns:(j + 1) * ns, i] = powers[j - 1 - i] @ bd
    qbar = sl.block_diag(*([q] * steps + [p]))
    nbar = np.zeros(((steps + 1) * ns, steps))
    for j in range(steps):
        nbar[j * ns:(j + 1) * ns, j] = n_
    cross = gam.T @ nbar
    h = 2 * (gam.T @ qbar @ gam + cross + cross.T + r * np.eye(steps))
    f = 2 * (gam.T @ qbar @ phi + nbar.T @ phi)
    e = np.zeros((steps, len(blocks)))
    start = 0
    for k, length in enumerate(blocks):
        e[start:start + length, k] = 1.0
        start += length
    return e.T @ h @ e, e.T @ f


def current_limit_torque(params: Any) -> float:
    """The summed torque of both motors at the current limit, for the controller's motor
    (``params``: hil_params_t's fields)."""
    return MotorParams(series=params.motor_type == MOTOR_SERIES, K=params.K, Ke=params.Ke,
                       R=params.R, L=params.L, v_bat=params.v_bat,
                       i_max=params.i_max).torque_at_limit


def design(params: Any, w: Hmpc) -> QpDesign:
    """The QP for the controller ``params`` (hil_params_t's fields) and controller.toml's
    [hmpc] settings ``w``."""
    a, b = linear_model(params)
    ad, bd = discretise(a, b, params.T)
    q, n_, r = stage_cost(a, b, w)
    p = sl.solve_discrete_are(ad, bd[:, None], q, np.array([[r]]), s=n_[:, None])
    lqr = (bd @ p @ ad + n_) / (r + bd @ p @ bd)
    h, f = condense(ad, bd, q, n_, r, p, w.blocks)
    u = current_limit_torque(params)
    h, f = h * u * u, f * u
    eig = np.linalg.eigvalsh(h)
    d = QpDesign(h=h, f=f, lipschitz=float(eig[-1]), mu=float(eig[0]), u_scale=u,
                 blocks=tuple(w.blocks), iterations=w.iterations, lqr_gain=lqr)
    biggest = largest_sum(d)
    if biggest >= 2**30:
        raise ConfigError(f"controller settings [hmpc]: blocks = {list(w.blocks)}: the QP's "
                          f"fixed-point sums could reach {biggest:.3g} >= 2^30 "
                          "(fewer blocks or other weights)")
    return d


def largest_sum(d: QpDesign) -> int:
    """The largest |sum| a row of the core's iterations can reach: the matrix row's
    absolute sum times the largest extrapolated iterate (|w| <= 1, |y| <= 1 + 2 beta) plus
    the carried remainder; the core's shortcut for >> 15 needs it below 2^30."""
    y_max = QP_ONE + (d.beta_q15 * 2 * QP_ONE + Q15 - 1) // Q15 + 1
    return int(np.abs(d.m_q15.astype(np.int64)).sum(axis=1).max()) * y_max + Q15


def solve_exact(d: QpDesign, s: np.ndarray, c: float, lo: float, hi: float) -> np.ndarray:
    """The QP's exact minimiser over lo <= w <= hi: with H = L L', 1/2 w'Hw + q'w is
    1/2 |L'w + L^-1 q|^2 + const, a bounded least-squares problem (BVLS)."""
    chol = np.linalg.cholesky(d.h)
    rhs = -sl.solve_triangular(chol, d.linear_term(s, c), lower=True)
    return lsq_linear(chol.T, rhs, bounds=(lo, hi), method="bvls", tol=1e-14).x

