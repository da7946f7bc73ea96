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
  torque at the current limit: H, F (gradient H w + F s);
- preconditioned (Jacobi): the decision scaled by D = diag(H)^-1/2, w = D z, which keeps
  the box a box and brings H's condition number from 134 to 54 (the default design), so
  the fast gradient needs fewer iterations (D = I where that is better: blocks of one
  length). The core iterates on w itself with a step of
  its own for each block, D^2 / L: L and mu are D H D's extreme eigenvalues, M = I -
  D^2 H / L in Q15, the gradient's coefficients D^2 F / L and D^2 H 1 / L, the momentum
  beta = (sqrt L - sqrt mu) / (sqrt L + sqrt mu) in Q15.

``solve_exact`` gives the QP's exact solution (bounded-variable least squares, scipy), the
reference the fixed-point solver is measured against (docs/controller.md).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sl
from scipy.optimize import lsq_linear

from hil_bench.config import ConfigError, Hmpc
from hil_bench.core import MOTOR_SERIES, QP_ONE, QP_Q_GRAD, QP_Q_PITCH, QP_Q_SPEED, QP_Q_TORQUE
from hil_bench.plant.dynamics import MechParams, MotorParams, linearise

Q15 = 32768
# The Q of the gradient's inputs: pitch, axle speed, pitch rate, TDC's share [N m].
GRADIENT_INPUT_Q = (QP_Q_PITCH, QP_Q_SPEED, QP_Q_SPEED, QP_Q_TORQUE)
STATE = (1, 2, 3)  # (theta, x', theta') in the plant's [x, theta, x', theta']


@dataclass(frozen=True)
class MotorFixed:
    """The box's and the torque's constants as the core takes them (hil_qp_t; hil_qp.c's
    hil_qp_box): a = v_bat / (R i_max) in Q12 rounded down (capped: series below 2^17 for
    the core's 32-bit division, where a smaller a only narrows the box), the motor speed's
    coefficient k (series K / R, pm Ke / (R i_max)) as k_hi 2^15 + k_lo = k 2^(k_sh + 19)
    rounded down, k_hi in [2^14, 2^15), and the plan's Q12 -> Q16 N m scale u_q >> u_shift."""

    series: bool
    a: int
    k_hi: int
    k_lo: int
    k_sh: int
    u_q: int
    u_shift: int


def largest_exponent(v: float, e_max: int) -> int:
    """The largest e <= e_max with round(v 2^e) <= 32767 (v >= 0): the most bits of an
    int16 mantissa."""
    e = e_max
    while v > 0 and round(v * 2.0**e) > 32767:
        e -= 1
    return e


def motor_fixed(params: Any, u_scale: float) -> MotorFixed:
    series = params.motor_type == MOTOR_SERIES
    ri = params.R * params.i_max
    k = params.K / params.R if series else params.Ke / ri
    e = largest_exponent(k, 21)  # k < 2048 (check_motor): e >= 4
    total = math.floor(k * 2.0 ** (e + 15))
    us = largest_exponent(u_scale * 16, 15)  # u_scale < 2047 N m: us >= 0
    a = min(math.floor(params.v_bat / ri * QP_ONE), 2**17 - 1 if series else 2**24 - 1)
    return MotorFixed(series=series, a=a, k_hi=total >> 15, k_lo=total & 0x7FFF, k_sh=e - 4,
                      u_q=round(u_scale * 16 * 2.0**us), u_shift=us)


@dataclass(frozen=True)
class QpDesign:
    """The condensed QP in units of u_scale: minimise 1/2 w'Hw + (F s - c H 1)'w."""

    h: np.ndarray  # (n, n)
    f: np.ndarray  # (n, 3)
    scale: np.ndarray  # (n,): the preconditioner D = diag(H)^-1/2
    lipschitz: float  # L: D H D's largest eigenvalue
    mu: float  # D H D's smallest
    u_scale: float  # summed torque of w = 1 [N m]: the current limit's
    blocks: tuple[int, ...]
    iterations: int
    lqr_gain: np.ndarray  # (3,): tau = -K s, the infinite-horizon LQR of the same cost
    motor: MotorFixed  # the box's and the torque's constants

    @property
    def step(self) -> np.ndarray:
        """Each block's step size, D^2 / L: the fast gradient on z = D^-1 w, in w."""
        return self.scale**2 / self.lipschitz

    @property
    def m(self) -> np.ndarray:
        """The iteration's matrix I - D^2 H / L (not symmetric)."""
        return np.eye(len(self.blocks)) - self.step[:, None] * self.h

    @property
    def m_q15(self) -> np.ndarray:
        return np.clip(np.rint(self.m * Q15), -Q15, Q15 - 1).astype(np.int16)

    @property
    def g(self) -> np.ndarray:
        """The gradient's state coefficients D^2 F / L [u_scale per unit of s]."""
        return self.step[:, None] * self.f

    @property
    def g1(self) -> np.ndarray:
        """Its coefficients of TDC's share c (in units of u_scale): D^2 H 1 / L."""
        return self.step * self.h.sum(axis=1)

    @property
    def condition(self) -> tuple[float, float]:
        """H's condition number without and with the preconditioner."""
        e = np.linalg.eigvalsh(self.h)
        return float(e[-1] / e[0]), self.lipschitz / self.mu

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

    @property
    def gradient_fixed(self) -> tuple[np.ndarray, list[int]]:
        """q's coefficients as the core takes them (hil_qp_t.g, .shift): column j of
        (g | -g1 / u_scale), the last per N m of TDC's share, as int16 mantissas of the
        largest exponent e_j that keeps them within +-32767; input j (in Q q_j) enters
        shifted right by q_j + e_j - 17 - Q_GRAD, so that every product lands in Q_GRAD."""
        coef = np.column_stack([self.g, -self.g1 / self.u_scale])
        mant, shifts = np.zeros(coef.shape, dtype=np.int16), []
        for j, q in enumerate(GRADIENT_INPUT_Q):
            big = float(np.abs(coef[:, j]).max())
            e = largest_exponent(big, 31 - q + 17 + QP_Q_GRAD)  # at most a shift of 31
            if e < 11 - q:  # a left shift beyond 27 would saturate all
                raise ConfigError(f"controller settings [hmpc]: the QP's gradient "
                                  f"coefficient {big:.4g} of input {j} is beyond its fixed "
                                  "point (other weights)")
            mant[:, j] = np.rint(coef[:, j] * 2.0**e)
            shifts.append(q + e - 17 - QP_Q_GRAD)
        return mant, shifts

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
    check_motor(params, u)
    plain = QpDesign(h=h, f=f, scale=np.ones(len(w.blocks)), lipschitz=0.0, mu=0.0, u_scale=u,
                     blocks=tuple(w.blocks), iterations=w.iterations, lqr_gain=lqr,
                     motor=motor_fixed(params, u))
    return preconditioned(plain, w)


def preconditioned(d: QpDesign, w: Hmpc) -> QpDesign:
    """``d`` with the preconditioner of the lower condition number, Jacobi's or none (for
    blocks of one length Jacobi's can be worse), of those the core's fixed point holds."""
    fits, errors, h = [], [], d.h
    for scale in (1.0 / np.sqrt(np.diag(h)), np.ones(len(h))):
        eig = np.linalg.eigvalsh(scale[:, None] * h * scale[None, :])
        cand = dataclasses.replace(d, scale=scale, lipschitz=float(eig[-1]), mu=float(eig[0]))
        try:
            check_fixed_point(cand, w)
            fits.append(cand)
        except ConfigError as e:
            errors.append(e)
    if not fits:
        raise errors[0]
    return min(fits, key=lambda c: c.lipschitz / c.mu)


def check_fixed_point(d: QpDesign, w: Hmpc) -> None:
    """The core's fixed point must hold the design: M within Q15, and every row's |M y|
    within SUM_MAX, so that with the gradient's part (clamped to +-8 units, where
    |M y| + 1 lets the clip decide alone) it fits int32."""
    where = f"controller settings [hmpc]: blocks = {list(w.blocks)}: the QP's"
    if np.abs(d.m).max() >= 1.0:
        raise ConfigError(f"{where} matrix has an entry of {np.abs(d.m).max():.3g}, beyond "
                          "the fixed point's +-1 (fewer blocks or other weights)")
    biggest = largest_sum(d)
    if biggest > SUM_MAX:
        raise ConfigError(f"{where} fixed-point sums could reach {biggest:.3g} > "
                          f"{SUM_MAX:.3g} (fewer blocks or other weights)")


# The largest |M y| + rem of a row in Q27: 7 units of u_scale (the core clamps q to 8).
SUM_MAX = 7 * 2**27 + Q15


# The box's motor-speed coefficient (series K / R, pm Ke / (R i_max)) must be below 2^11
# (the core shifts k w right into Q12), the torque at the current limit
# below 2^11 N m (its Q12 -> Q16 scale an int16).
BOX_K_MAX = 2048.0
U_SCALE_MAX = 2047.0


def check_motor(params: Any, u_scale: float) -> None:
    """The core's fixed-point box and torque must hold the motor's constants."""
    k = (params.K / params.R if params.motor_type == MOTOR_SERIES
         else params.Ke / (params.R * params.i_max))
    if not 0 <= k < BOX_K_MAX:
        raise ConfigError(f"motor: the horizon MPC's box needs K / R (series) or "
                          f"Ke / (R i_max) (pm) in [0, {BOX_K_MAX:g}), not {k:.4g}")
    if u_scale >= U_SCALE_MAX:
        raise ConfigError(f"motor: the horizon MPC needs the summed torque at the current "
                          f"limit below {U_SCALE_MAX:g} N m, not {u_scale:.4g}")


def largest_sum(d: QpDesign) -> int:
    """The largest |sum| a row of the core's iterations can reach: the matrix row's
    absolute sum times the largest extrapolated iterate (|w| <= 1, |y| <= 1 + 2 beta) plus
    the carried remainder (Q27)."""
    y_max = QP_ONE + (d.beta_q15 * 2 * QP_ONE + Q15 - 1) // Q15 + 1
    return int(np.abs(d.m_q15.astype(np.int64)).sum(axis=1).max()) * y_max + Q15


def solve_exact(d: QpDesign, s: np.ndarray, c: float, lo: float, hi: float) -> np.ndarray:
    """The QP's exact minimiser over lo <= w <= hi: with H = L L', 1/2 w'Hw + q'w is
    1/2 |L'w + L^-1 q|^2 + const, a bounded least-squares problem (BVLS)."""
    chol = np.linalg.cholesky(d.h)
    rhs = -sl.solve_triangular(chol, d.linear_term(s, c), lower=True)
    return lsq_linear(chol.T, rhs, bounds=(lo, hi), method="bvls", tol=1e-14).x

