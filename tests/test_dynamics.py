"""The plant's equations of motion, integrator and motor models."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hil_bench.config import Lean, Push, load_run
from hil_bench.plant.disturbance import disturbance_params
from hil_bench.plant.dynamics import (
    constants,
    deriv_at,
    linearise,
    make_deriv,
    mechanical_energy,
    rk4_step,
)
from hil_bench.plant.plant import PlantParams


@pytest.fixture(scope="module")
def pp() -> PlantParams:
    return PlantParams.from_run(load_run("paper-nodelay"))


def frictionless(pp: PlantParams):
    return dataclasses.replace(pp.mech, b_m=0.0, b_w=0.0)


def zero(t: float) -> float:
    return 0.0


def test_linearisation_matches_design_check_values(pp):
    a, b = linearise(frictionless(pp))
    # docs/model.md check values: x'' = -9.2475 th + 0.095559 tau, th'' = 10.3110 th - 0.056549 tau
    assert a[2][1] == pytest.approx(-9.2475, abs=1e-4)
    assert a[3][1] == pytest.approx(10.3110, abs=1e-4)
    assert b[2] == pytest.approx(0.095559, abs=1e-6)
    assert b[3] == pytest.approx(-0.056549, abs=1e-6)
    m = pp.mech
    m11 = m.M + 2 * m.m + 2 * m.Iw / m.r**2
    assert m11 == pytest.approx(111.5)
    assert m11 * (m.Ip + m.M * m.l**2) - (m.M * m.l) ** 2 == pytest.approx(10813.7, abs=0.05)
    poles = sorted(np.linalg.eigvals(np.array(a)).real)
    assert poles == pytest.approx([-3.2111, 0.0, 0.0, 3.2111], abs=1e-4)


def test_linearisation_agrees_with_nonlinear_model(pp):
    """Finite differences of the nonlinear model about upright give the same A and b."""
    mech = pp.mech
    a, b = linearise(mech)
    eps = 1e-6

    def acc(th, xd, thd, tau):
        # the motor torque as a current in the series motor: tau = 2 K i^2
        i = math.copysign(math.sqrt(abs(tau) / (2 * pp.motor.K)), tau)
        d = make_deriv(mech, pp.motor, zero, zero)(0.0, (0.0, th, xd, thd, i, i), 0.0, 0.0)
        return np.array(d[2:4])

    base = acc(0.0, 0.0, 0.0, 0.0)
    for j, kw in [(1, "th"), (2, "xd"), (3, "thd")]:
        args = {"th": 0.0, "xd": 0.0, "thd": 0.0, "tau": 0.0, kw: eps}
        col = (acc(**args) - base) / eps
        assert col == pytest.approx([a[2][j], a[3][j]], rel=1e-4, abs=1e-6)
    col = (acc(0.0, 0.0, 0.0, 1e-3) - base) / 1e-3
    assert col == pytest.approx([b[2], b[3]], rel=1e-4)


def test_rk4_conserves_energy_without_friction_and_torque(pp):
    mech = frictionless(pp)
    c, d = constants(mech, pp.motor), disturbance_params(Lean(), 0.0, Push(force_n=0.0))
    h = pp.period / pp.substeps  # the default step
    y = (0.0, 0.3, 0.0, 0.0, 0.0, 0.0)  # let it fall and swing through: no ground here
    e0 = mechanical_energy(mech, y)
    scale = 2 * mech.M * mech.g * mech.l  # the energy range the motion spans
    worst = farthest = 0.0
    for k in range(int(10.0 / h)):
        y = rk4_step(k * h, y, h, 0.0, 0.0, c, d)
        worst = max(worst, abs(mechanical_energy(mech, y) - e0))
        farthest = max(farthest, abs(y[1]))
    assert farthest > 2.0  # it really fell through and swung, far from upright
    assert worst / scale < 1e-6


def test_rk4_agrees_with_solve_ivp_on_a_nonlinear_trajectory(pp):
    run = load_run("paper-nodelay")  # the plant's own RK4 and disturbances, eq. 32 lean
    c = constants(pp.mech, pp.motor)
    d = disturbance_params(run.scenario.lean, 130.0, Push(force_n=0.0))
    vl, vr = 6.0, 4.0  # unequal voltages: both motor channels and the nonlinearity work
    y0 = (0.0, 0.1, 0.0, 0.0, 0.0, 0.0)
    t_end, h = 1.0, pp.period / pp.substeps
    y = y0
    for k in range(int(round(t_end / h))):
        y = rk4_step(k * h, y, h, vl, vr, c, d)
    ref = solve_ivp(
        lambda t, s: deriv_at(t, tuple(float(v) for v in s), vl, vr, c, d),
        (0, t_end),
        y0,
        method="DOP853",
        rtol=1e-11,
        atol=1e-11,
    )
    assert ref.success
    assert abs(ref.y[1, -1] - y0[1]) > 0.3  # a large, nonlinear motion
    assert abs(y[1] - ref.y[1, -1]) < 1e-5  # rad
    assert np.allclose(y, ref.y[:, -1], rtol=1e-5, atol=1e-5)


def _current_steady_state(pp, series: bool, v: float, w: float) -> float:
    motor = dataclasses.replace(pp.motor, series=series, K=0.03 if series else 2.0)
    deriv = make_deriv(pp.mech, motor, zero, zero)
    r = pp.mech.r
    i = 0.0
    h = 1e-4
    for _ in range(20000):  # 2 s: 200 electrical time constants
        # mechanical state frozen at motor speed w (x' = r w, th' = 0): only di/dt is used
        def di(cur):
            return deriv(0.0, (0.0, 0.0, r * w, 0.0, cur, cur), v, v)[4]

        k1 = di(i)
        k2 = di(i + 0.5 * h * k1)
        k3 = di(i + 0.5 * h * k2)
        k4 = di(i + h * k3)
        i += h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return i


def test_series_motor_reaches_its_analytic_steady_state(pp):
    v, w = 12.0, 5.0
    expected = v / (pp.motor.R + 0.03 * w)  # R i + K |i| w = V
    assert _current_steady_state(pp, True, v, w) == pytest.approx(expected, rel=1e-6)


def test_pm_motor_reaches_its_analytic_steady_state(pp):
    v, w = 20.0, 5.0
    expected = (v - pp.motor.Ke * w) / pp.motor.R  # R i + Ke w = V
    assert _current_steady_state(pp, False, v, w) == pytest.approx(expected, rel=1e-6)


def test_driver_current_limit_holds():
    """Full duty into a nearly stalled series motor would drive ~320 A: the plant's driver
    holds the current at i_max."""
    from hil_bench.plant import Plant

    plant = Plant(load_run("paper-nodelay", duration_s=1.0))
    peak = 0.0
    for _ in range(20):
        plant.advance(32767, 32767)
        peak = max(peak, abs(plant.y[4]), abs(plant.y[5]))
    assert peak == pytest.approx(plant.params.motor.i_max)
