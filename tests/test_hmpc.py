"""The horizon MPC (modes hmpc, hmpc+tdc): its offline design, the core's fixed-point QP
solver against the exact QP, its constraints in closed loop, and SIL == HIL lockstep."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from hil_bench import hmpc
from hil_bench import hmpc_check as hc
from hil_bench.api import run_config
from hil_bench.config import ConfigError, RunConfig, load_run
from hil_bench.core import MOTOR_SERIES, QP_ONE, QP_Q_SPEED, Core, QpSolver, fixed, model_linear
from hil_bench.link.protocol import Flag
from hil_bench.params import params_for_run
from hil_bench.plant.plant import Plant

# What the docs state (docs/controller.md, "Horizon MPC"), with room for another machine's
# float rounding in the ride (the QPs' solutions themselves are exact integer arithmetic).
WARM_DU_P50_NM, WARM_DU_MAX_NM = 2.0, 40.0  # the config's iterations, warm-started
FLOOR_DU_MAX_NM = 1.0  # 255 iterations, cold: what the Q12 fixed point leaves
BOX_INWARD_LSB = 3  # the fixed-point box within this many Q12 steps inside the exact one


def test_a_virtual_mcu_run_designs_its_qp_once(monkeypatch):
    """The firmware's parameter hash and the handshake's check share one assembly of the
    parameters: the QP is designed once per run (it was twice)."""
    if shutil.which("avr-gcc") is None:
        pytest.skip("avr-gcc not installed")
    designs, real = [], hmpc.design

    def counted(params, w):
        designs.append(w)
        return real(params, w)

    monkeypatch.setattr(hmpc, "design", counted)
    res = run_config(load_run("paper-delay2", controller="hmpc", duration_s=0.3),
                     target="vmcu", pacing="lockstep", rerun=False)
    assert res.summary["completed"] and res.summary["steps"] == 30
    assert len(designs) == 1


@pytest.mark.parametrize("impulse_ns", [120.0, 400.0])  # it stays up; it falls
def test_a_ride_has_the_qp_of_every_balancing_step_of_the_sil_run(impulse_ns):
    """A ride is the SIL run (the one loop): one QP per balancing step after the first, up
    to the period the vehicle fell in."""
    run = pushed("hmpc", impulse_ns, duration=3.0)
    _, instances = hc.ride(run)
    sil = run_config(run)
    k, balancing = sil.arrays["k"], (sil.arrays["flags"] & Flag.BALANCING) != 0
    fell = sil.summary["fall_time_s"]
    assert sil.summary["fell"] == (impulse_ns > 200)
    last = run.steps if fell is None else int(fell * run.vehicle.sampling.rate_hz)
    assert len(instances) == np.count_nonzero(balancing & (k > 0) & (k <= last)) > 50


def pushed(controller: str, impulse_ns: float, duration: float = 4.0) -> RunConfig:
    """The push scenario with a 0.1 s push of ``impulse_ns`` at 1 s."""
    run = load_run("push", controller=controller, duration_s=duration)
    push = dataclasses.replace(run.scenario.push, force_n=impulse_ns / 0.1)
    return dataclasses.replace(run, scenario=dataclasses.replace(run.scenario, push=push))


def tilted(controller: str, pitch_deg: float, duration: float = 3.0) -> RunConfig:
    """paper-delay2 without the rider's lean, starting at ``pitch_deg``: a recovery that
    needs the motors' full torque."""
    run = load_run("paper-delay2", controller=controller, duration_s=duration)
    sc = dataclasses.replace(run.scenario, lean=dataclasses.replace(run.scenario.lean,
                                                                    kind="none"),
                             initial=dataclasses.replace(run.scenario.initial,
                                                         pitch_deg=pitch_deg))
    return dataclasses.replace(run, scenario=sc)


@pytest.fixture(scope="module")
def ride():
    """The QPs of a ride that the constraints shape: hmpc, d = 2, a 120 N s push."""
    run = pushed("hmpc", 120.0)
    params, instances = hc.ride(run)
    design = hmpc.design(params, run.controller.hmpc)
    return params, design, instances, hc.exact(design, instances)


def test_the_design_uses_the_cores_own_linear_model():
    params = params_for_run(load_run("paper-delay2", controller="hmpc"))
    a, b = hmpc.linear_model(params)
    a_c, b_c = model_linear(params)
    assert np.allclose(a, a_c, rtol=1e-5, atol=1e-6) and np.allclose(b, b_c, rtol=1e-5)


def test_without_active_limits_the_first_torque_is_the_lqrs():
    """One-sample blocks over the horizon and the Riccati terminal cost: the QP's
    unconstrained first torque is the infinite-horizon LQR's, to rounding. The config's
    blocks hold later torques constant over several samples, which moves it by < 0.5 %;
    and the core's fixed-point solver gets there within 1 N m."""
    run = load_run("paper-delay2", controller="hmpc")
    params = params_for_run(run)
    full = hmpc.design(params, dataclasses.replace(run.controller.hmpc, blocks=(1,) * 20))
    blocked = hmpc.design(params, run.controller.hmpc)
    solver = QpSolver(params)
    for s in ([0.02, 0.0, 0.0], [0.0, 0.3, 0.0], [0.01, -0.2, 0.05], [-0.015, 0.1, -0.1]):
        s = np.array(s)
        lqr = -float(blocked.lqr_gain @ s)
        exact_full = np.linalg.solve(full.h, -full.f @ s)[0] * full.u_scale
        exact_blocked = np.linalg.solve(blocked.h, -blocked.f @ s)[0] * blocked.u_scale
        assert exact_full == pytest.approx(lqr, rel=1e-9)
        assert exact_blocked == pytest.approx(lqr, rel=5e-3)
        assert abs(lqr) < 0.5 * blocked.u_scale  # the limits are far
        fixed = solver.solve(tuple(s), 0.0, solver.box(0.0), 255, warm=False)
        assert fixed[0] / QP_ONE * blocked.u_scale == pytest.approx(exact_blocked, abs=1.0)


def test_the_fixed_point_solver_meets_its_stated_suboptimality(ride):
    """On every QP of a pushed ride: the config's iterations, warm-started as the control
    step does, against the exact solution (BVLS)."""
    params, design, instances, best = ride
    warm = hc.suboptimality(design, instances, hc.replay(params, instances,
                                                         design.iterations), best)
    print(f"\n{design.iterations} iterations, warm, along the ride: {warm}")
    assert warm["du_p50_nm"] <= WARM_DU_P50_NM and warm["du_max_nm"] <= WARM_DU_MAX_NM


def test_on_qps_where_the_box_binds_the_solver_converges_to_the_exact_solution():
    """Random QPs, the box binding in about half of them, from a cold start: the error
    falls with the iterations to what the Q12 fixed point leaves (docs/controller.md)."""
    run = load_run("push", controller="hmpc")
    params = params_for_run(run)
    design = hmpc.design(params, run.controller.hmpc)
    instances = hc.random_instances(params, 200)
    best = hc.exact(design, instances)
    got = {n: hc.suboptimality(design, instances, hc.replay(params, instances, n, warm=False),
                               best) for n in (5, 20, 255)}
    print(f"\n{got}")
    assert 0.3 < got[255]["active"] < 0.8
    assert got[5]["du_p50_nm"] > got[20]["du_p50_nm"] and got[5]["gap_p50"] > got[20]["gap_p50"]
    assert got[255]["du_max_nm"] <= FLOOR_DU_MAX_NM and got[255]["gap_max"] < 0.01


def test_the_plan_stays_in_the_box_and_the_motors_never_clip_it():
    """hmpc recovering from 8 deg, which takes the motors' full torque: every balancing
    step's torque is within the box at the predicted motor speed, on it for some steps,
    and reaches the motors unclipped (the lower layer's current limit has nothing to cut);
    the one-step MPC in the same ride asks for more than the motors give."""
    def steps(controller: str):
        run = tilted(controller, 8.0)
        params = params_for_run(run)
        core, plant, solver = Core(params), Plant(run), QpSolver(params)
        for _ in range(run.steps):
            o = core.step(plant.sense())
            if o.flags & Flag.BALANCING:
                yield params, solver, o
            plant.advance(o.duty[0], o.duty[1])

    on_box = 0
    for params, solver, o in steps("hmpc"):
        lo, hi = solver.box(o.pred_speed / params.r - o.pred_rate)
        scale = params.qp.u_scale / QP_ONE
        assert lo * scale - 1e-3 <= o.tau_mpc <= hi * scale + 1e-3
        assert o.tau_cmd == pytest.approx(o.tau_mpc, rel=1e-5, abs=1e-4)
        on_box += min(o.tau_mpc - lo * scale, hi * scale - o.tau_mpc) < 1e-3
    assert on_box >= 3
    clipped = sum(abs(o.tau_cmd - o.tau_mpc) > 1.0 for _, _, o in steps("mpc+tdc"))
    assert clipped >= 1


def with_motor(run: RunConfig, kind: str) -> RunConfig:
    v = run.vehicle
    return dataclasses.replace(run, vehicle=dataclasses.replace(
        v, motor=dataclasses.replace(v.motor, type=kind)))


def exact_box(p, w: float) -> tuple[float, float]:
    """The box at motor speed w in Q12 of the current limit's torque, in float64 from the
    motor's parameters: the current limit and |V| <= v_bat (docs/controller.md)."""
    if p.motor_type == MOTOR_SERIES:
        def upper(x: float) -> float:
            drop = abs(p.R + p.K * x)
            i = p.i_max if drop * p.i_max <= p.v_bat else p.v_bat / drop
            return QP_ONE * (i / p.i_max) ** 2
        return -upper(-w), upper(w)
    i_hi = min(max((p.v_bat - p.Ke * w) / p.R, -p.i_max), p.i_max)
    i_lo = min(max((-p.v_bat - p.Ke * w) / p.R, -p.i_max), i_hi)
    return QP_ONE * i_lo / p.i_max, QP_ONE * i_hi / p.i_max


@pytest.mark.parametrize("motor", ["series", "pm"])
def test_the_fixed_point_box_never_leaves_the_motors_limits(motor):
    """The core's integer box (hil_qp_box: no sqrt, no float) against the exact one over
    the motor speeds the Q24 input holds: never outside it, and within BOX_INWARD_LSB of
    it; the current limit alone in the middle, the duty limit narrowing it at speed."""
    params = params_for_run(with_motor(load_run("push", controller="hmpc"), motor))
    solver = QpSolver(params)
    speeds = np.concatenate([np.linspace(-127.9, 127.9, 4001), [-128.0, 0.0, 127.99999]])
    for w in speeds:
        lo, hi = solver.box(float(w))
        e_lo, e_hi = exact_box(params, fixed(float(w), QP_Q_SPEED) / 2**QP_Q_SPEED)
        assert e_lo - 1e-9 <= lo <= hi <= e_hi + 1e-9, w
        assert hi - e_hi > -BOX_INWARD_LSB and e_lo - lo > -BOX_INWARD_LSB, w
    assert solver.box(0.0) == (-QP_ONE, QP_ONE)
    assert solver.box(100.0)[1] < QP_ONE // 2 and solver.box(-100.0)[0] > -QP_ONE // 2


def test_the_qp_takes_its_inputs_range_limits_without_overflow(root):
    """Every input of the QP at its format's limits (int32's, so +-8 rad, +-128 m/s, +-128
    rad/s, +-32768 N m, and the motor speed): the sanitizer build (UBSan: signed overflow,
    shifts) runs them clean, and the plan stays in the box."""
    res = subprocess.run(["make", "-s", "-C", str(root / "firmware"), "sanitize"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    libs = [subprocess.run(["gcc", f"-print-file-name={n}"], capture_output=True,
                           text=True).stdout.strip() for n in ("libasan.so", "libubsan.so")]
    code = (
        "import itertools\n"
        "from hil_bench.config import load_run\n"
        "from hil_bench.core import QpSolver\n"
        "from hil_bench.params import params_for_run\n"
        "import ctypes as C\n"
        "edges = (-2**31, -2**31 + 1, -1, 0, 1, 2**31 - 1)\n"
        "for motor in ('series', 'pm'):\n"
        "    run = load_run('push', controller='hmpc+tdc')\n"
        "    import dataclasses as d\n"
        "    v = run.vehicle\n"
        "    run = d.replace(run, vehicle=d.replace(v, motor=d.replace(v.motor, type=motor)))\n"
        "    sol = QpSolver(params_for_run(run))\n"
        "    lib, qp = sol.lib, C.byref(sol.params.qp)\n"
        "    for w in edges:\n"
        "        lo, hi = C.c_int16(), C.c_int16()\n"
        "        lib.hil_qp_box(qp, w, C.byref(lo), C.byref(hi))\n"
        "        assert -4096 <= lo.value <= hi.value <= 4096, (w, lo, hi)\n"
        "    for s0, s1, s2, c in itertools.product(edges, repeat=4):\n"
        "        plan = (C.c_int16 * 8)(*([4096, -4096] * 4))\n"
        "        lib.hil_qp_solve(qp, C.byref((C.c_int32 * 3)(s0, s1, s2)), c, -3000, 2000, 3,\n"
        "                         C.byref(plan))\n"
        "        assert all(-3000 <= x <= 2000 for x in plan), plan[:]\n"
        "        lib.hil_qp_torque(qp, C.byref(plan))\n"
        "print('clean')\n"
    )
    env = {**os.environ, "LD_PRELOAD": ":".join(libs),
           "ASAN_OPTIONS": "detect_leaks=0:abort_on_error=1",
           "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1",
           "HIL_BENCH_CORE_LIB": str(root / "firmware/build/sanitize/libhilcore.so")}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, cwd=root, timeout=300)
    assert res.returncode == 0 and "clean" in res.stdout, res.stderr[-2000:]
    assert "runtime error" not in res.stderr


def test_the_first_blocks_torque_is_the_plans_in_newton_metres():
    """hil_qp_torque: the plan's first block (Q12 of u_scale) as Q16 N m, to the Q16 step."""
    params = params_for_run(load_run("push", controller="hmpc"))
    solver = QpSolver(params)
    for s in ([0.02, 0.0, 0.0], [-0.1, 1.0, 0.5], [0.3, -2.0, -1.0]):
        plan = solver.solve(tuple(s), 0.0, solver.box(0.0), 20, warm=False)
        assert solver.torque() == pytest.approx(plan[0] / QP_ONE * params.qp.u_scale,
                                                abs=2**-16)


@pytest.mark.parametrize("accel, blocks", [(5.0, (1, 1, 1, 1, 2, 2, 4, 8)),
                                           (1e4, (1, 1, 1, 1, 2, 2, 4, 8)),
                                           (50.0, (3, 3, 3, 3, 2, 2, 2, 2)),
                                           (500.0, (1,) * 8)])
def test_the_fixed_point_sums_stay_within_int32(accel, blocks):
    """The core's iterations sum M y, the gradient's part (clamped to 8 units) and the
    carried remainder in int32: the design bounds |M y| by 7 units (a design past it is
    refused); from the shipped weights to far heavier and lighter ones there is a design
    within it, Jacobi-preconditioned where that fits and helps, plain otherwise."""
    run = load_run("paper-delay2", controller="hmpc")
    w = dataclasses.replace(run.controller.hmpc, accel=accel, blocks=blocks,
                            horizon=sum(blocks))
    d = hmpc.design(params_for_run(run), w)
    assert hmpc.largest_sum(d) <= hmpc.SUM_MAX < 2**31 - 8 * 2**27 - 2**15
    plain, preconditioned = d.condition
    assert preconditioned <= plain
    if accel == 5.0:  # the shipped design: preconditioned
        assert preconditioned < 0.5 * plain


@pytest.mark.parametrize("text, key", [
    ("blocks = [1, 1, 2]", "sum to 4, not the horizon 20"),
    ("blocks = [1, 1, 1, 1, 1, 1, 1, 1, 12]", "1 to 8 blocks"),
    ("blocks = [20, 0]", "blocks[1]"),
    ("blocks = 20", "must be an array of integers"),
])
def test_bad_blocks_are_one_line_errors(tmp_path, root, text, key):
    ctl = (root / "config" / "controller.toml").read_text()
    ctl = "\n".join(text if line.startswith("blocks =") else line for line in ctl.splitlines())
    (tmp_path / "controller.toml").write_text(ctl)
    (tmp_path / "s.toml").write_text('controller_settings = "controller.toml"\n'
                                     'duration_s = 1.0\n[controller]\nmode = "hmpc"\n')
    with pytest.raises(ConfigError) as e:
        load_run(str(tmp_path / "s.toml"))
    assert key in str(e.value) and "controller.toml" in str(e.value)
    assert "\n" not in str(e.value)


def test_hmpc_tdc_in_lockstep_on_the_virtual_mcu_equals_sil():
    """hmpc+tdc under a 120 N s push, 3 s against the firmware in lockstep: the same bits
    as the host build (the AVR's multiply-accumulate in assembly, the host's in C), and the
    step within its cycle budget."""
    if shutil.which("avr-gcc") is None:
        pytest.skip("avr-gcc not installed")
    run = pushed("hmpc+tdc", 120.0, duration=3.0)
    hil = run_config(run, target="vmcu", pacing="lockstep", rerun=False)
    sil = run_config(run)
    s = hil.summary
    assert s["completed"] and not s["fell"] and s["deadline_misses"] == 0
    for col in ("pitch", "est_pitch", "duty_l", "duty_r", "tau_cmd", "h_hat"):  # ACTUATE
        assert np.array_equal(hil.arrays[col], sil.arrays[col]), col
    print(f"\nhmpc+tdc cycles {s['fw_cycles']}")
    assert s["fw_cycles"]["max"] <= 96_000
