"""hil-bench push-limit: the bisection on a real small case (SIL runs on a real Dask
cluster), checked against single runs at the limit found and just past it."""

import json

import pytest

from hil_bench.api import run_config
from hil_bench.config import apply_values, load_run
from hil_bench.sweep.pushlimit import PULSE_S


def pushed(impulse_ns: float) -> dict:
    cfg = load_run("push", controller="mpc", delay=2, duration_s=3.0, seed=1)
    cfg = apply_values(cfg, {"push.force_n": impulse_ns / PULSE_S,
                             "push.duration_s": PULSE_S}, "test")
    return run_config(cfg).summary


def test_the_limit_found_stands_and_just_past_it_falls(tmp_path, run_cli):
    out = tmp_path / "limit.json"
    r = run_cli("push-limit", "--controller", "mpc", "--delay", "2", "--duration", "3",
                "--seeds", "1", "--tol", "5", "--workers", "1", "--json", str(out),
                timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert {"controller", "delay", "impulse_ns", "runs"} <= set(res)
    assert (res["controller"], res["delay"], res["seeds"]) == ("mpc", 2, [1])
    lo, hi = res["impulse_ns"], res["falls_at_ns"]
    assert 0 < hi - lo <= 5.0 and res["runs"] >= 3
    assert not pushed(lo)["fell"] and pushed(hi)["fell"]
    assert f"survives {lo:.2f} N s" in r.stdout


def test_bad_options_are_one_line_errors(run_cli):
    for args, message in ((["--seeds", "0"], "--seeds 0: must be at least 1"),
                          (["--tol", "0"], "--tol 0: must be > 0 N s"),
                          (["--controller", "lqr"], "invalid choice: 'lqr'")):
        r = run_cli("push-limit", "--duration", "1", "--workers", "1", *args)
        assert r.returncode == 2 and message in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_the_current_limit_bound_is_where_full_torque_stops_saving_the_linear_vehicle():
    """current_limit_bound against a plain integration of the linearised plant: a push of
    the bound x (1 -+ 1 %), then the full opposing torque from (1 + d) samples after its
    start, held: below the bound the torque wins and the body ends up tilted against the
    push, above it the body falls the push's way whatever the motors do."""
    import numpy as np
    from scipy.integrate import solve_ivp

    from hil_bench.plant.dynamics import linearise, push_input
    from hil_bench.plant.plant import PlantParams
    from hil_bench.sweep.pushlimit import current_limit_bound

    cfg = load_run("push", delay=2)
    pp = PlantParams.from_run(cfg)
    a, b = (np.array(m) for m in linearise(pp.mech))
    e = np.array(push_input(pp.mech))
    tau_max, t_react = pp.motor.torque_at_limit, 3 * pp.period
    bound = current_limit_bound(cfg)
    assert 5000.0 < bound < 5600.0

    def pitch_at_3s(impulse_ns: float) -> float:
        def f(t: float, y: np.ndarray) -> np.ndarray:
            push = impulse_ns / PULSE_S if t < PULSE_S else 0.0
            tau = tau_max if t >= t_react else 0.0  # tau > 0 pitches the body back
            return a @ y + b * tau + e * push
        sol = solve_ivp(f, (0.0, 3.0), np.zeros(4), max_step=1e-3, rtol=1e-10, atol=1e-12)
        return float(sol.y[1, -1])

    below, above = pitch_at_3s(0.99 * bound), pitch_at_3s(1.01 * bound)
    assert np.sign(below) != np.sign(above)


@pytest.mark.parametrize(("args", "message"), [
    (["--tol", "nan"], "--tol nan: must be > 0 N s and finite"),
    (["--tol", "inf"], "--tol inf: must be > 0 N s and finite"),
    (["--tol", "1e999"], "--tol inf: must be > 0 N s and finite"),
    (["--tol", "-1"], "--tol -1: must be > 0 N s and finite"),
    (["--duration", "nan"], "--duration must be finite, got nan"),
    (["--duration", "inf"], "--duration must be finite, got inf"),
    (["--duration", "0"], "--duration = 0.0 is out of range: must be > 0"),
    (["--duration", "-2"], "--duration = -2.0 is out of range: must be > 0"),
    (["--delay", "-1"], "--delay = -1 is out of range: must be >= 0"),
    (["--predict-delay", "-1"], "--predict-delay = -1 is out of range: must be >= 0"),
    (["--seeds", "-3"], "--seeds -3: must be at least 1"),
    (["--workers", "0"], "--workers 0: must be at least 1"),
    # the push at 1 s (scenario push) can never happen in a 0.5 s run, nor end in 1.05 s
    (["--duration", "0.5"], "--duration 0.5: the run ends before the push does"),
    (["--duration", "1.05"], "--duration 1.05: the run ends before the push does"),
])
def test_every_numeric_option_out_of_range_is_refused_before_any_work(run_cli, args, message):
    """Defect 13 and the --duration drift: one line naming the option and its value, exit
    2, and no impulse tried (each tried impulse prints a line) nor cluster started."""
    r = run_cli("push-limit", "--workers", "1", *args, timeout=120)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert "N s:" not in r.stderr and r.stdout == ""
