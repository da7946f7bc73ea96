"""The fixed-point control step against its float reference (firmware/ref/hil_ref.c), and
its formats at their range limits (docs/firmware.md, "Fixed point")."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from hil_bench.api import run_config
from hil_bench.commands.reproduce import CASES
from hil_bench.config import apply_values, load_run
from hil_bench.core import Core, RefCore
from hil_bench.params import params_for_run
from hil_bench.runner import endpoints

# The largest difference of each recorded quantity between a run with the fixed-point step
# and the same run with the float step, over each paper case (closed loop, the same seed:
# the sensor noise is the same, the trajectories part only by what the steps do apart);
# docs/firmware.md states them. Quantities in SI units (records.COLUMNS).
BOUNDS = {  # twice the largest seen over the 19 cases (2026-12-17)
    "pitch": 1e-3, "est_pitch": 1e-3, "est_rate": 1.2e-2, "est_speed": 3e-2,  # rad, rad/s, m/s
    "h_hat": 0.1, "tau_cmd": 10.0, "i_cmd": 25.0, "v_cmd": 7.0,  # rad/s^2, N m, A, V
    "duty_l": 4600,  # Q15 LSB: near zero current a series motor's sqrt amplifies the torque's
}


def _case_run(case):
    run = load_run(case.scenario, controller=case.controller, delay=case.delay,
                   predict_delay=case.predict_delay)
    return apply_values(run, dict(case.values), case.key) if case.values else run


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.key)
def test_every_paper_case_keeps_its_result(case, monkeypatch):
    """Closed loop, each with its own step: the same falls, max |pitch| within 2 % of the
    float step's (every row of docs/results.md), every quantity within its bound."""
    run = _case_run(case)
    fixed = run_config(run, rerun=False)
    with monkeypatch.context() as m:
        m.setattr(endpoints, "Core", RefCore)
        ref = run_config(run, rerun=False)
    f, r = fixed.summary, ref.summary
    assert f["fell"] == r["fell"], case.key
    if not r["fell"]:
        assert abs(f["max_abs_pitch_deg"] - r["max_abs_pitch_deg"]) <= 0.02 * r["max_abs_pitch_deg"]
        diff = {n: float(np.nanmax(np.abs(fixed.arrays[n].astype(float) - ref.arrays[n])))
                for n in BOUNDS}
        over = {n: v for n, v in diff.items() if v > BOUNDS[n]}
        assert not over, f"{case.key}: {over}"


def _extreme_frames() -> list[tuple[int, int, int, int, int]]:
    """Sensor values at their limits: full-scale gyro both ways, a saturated and a
    sign-flipping accelerometer, encoders that wrap past int32, and a standing start."""
    frames = [(0, 0, 8192, 0, 0)] * 5
    big = 2**31 - 3000
    for k in range(60):
        g = 32767 if k % 2 else -32768
        frames.append((g, 32767 if k % 3 else -32768, -32768 if k % 5 else 32767,
                       big + 997 * k, -big - 991 * k))
    frames += [(0, 0, 8192, 0, 0)] * 5 + [(12000, -4000, 7000, 40 * k, 40 * k) for k in range(30)]
    return frames


RANGE_CODE = """
import ctypes, sys
from hil_bench.config import apply_values, load_run
from hil_bench.core import Core, RefCore
from hil_bench.params import params_for_run
from hil_bench.plant.sensors import SensorFrame
frames = {frames!r}
for scenario, controller, delay, values in {variants!r}:
    run = load_run(scenario, controller=controller, predict_delay=delay)
    run = apply_values(run, values, "range test") if values else run
    p = params_for_run(run)
    core = Core(p)
    for f in frames:
        o = core.step(SensorFrame(*f))
        assert abs(o.duty[0]) <= 32767 and abs(o.i_cmd) <= p.i_max + 1e-3, (scenario, o.i_cmd)
# closed loop through the plant's own faults: the battery sags, the current limit drops, a
# push throws the vehicle over (the controller at its limits for seconds)
from hil_bench.api import run_config
events = [{{"t": 0.5, "fault": {{"kind": "battery_sag", "v_bat": 20.0}}}},
          {{"t": 1.0, "fault": {{"kind": "current_limit", "i_max": 20.0}}}},
          {{"t": 1.5, "push": {{"force_n": 4000.0, "duration_s": 0.1}}}}]
for controller in ("mpc+tdc", "hmpc+tdc"):
    for values in ({{}}, {{"estimator.kind": "kinematic", "lower.current": "observed"}}):
        run = load_run("paper-delay2", controller=controller, duration_s=3.0, events=events)
        run_config(apply_values(run, values, "range test") if values else run, rerun=False)
print("clean")
"""

NEW = {"estimator.kind": "kinematic", "lower.current": "observed"}
VARIANTS = [  # scenario, controller, predict_delay, config values
    ("paper-delay2", "mpc+tdc", None, {}),
    ("paper-delay2", "mpc+tdc", 6, {}),
    ("paper-delay2", "mpc+tdc", None, NEW),
    ("paper-delay2", "hmpc+tdc", None, NEW),
    ("fast-500", "mpc+tdc", None, {"driver.v_bat": 30.0}),  # a sagging battery
    ("paper-delay2", "mpc+tdc", None, {"motor.type": "pm"}),
    ("paper-delay2", "mpc+tdc", None, {"motor.type": "pm", "lower.current": "observed"}),
]


def test_every_input_at_its_range_limits_stays_in_range(root):
    """The sanitizer build checks every product's int32 range (HIL_FX_CHECK) and UBSan every
    sum: full-scale gyro and accelerometer, wrapping encoders, the current limit (the
    vehicle tilted and spinning asks for far more) and a low battery, in every mode; then
    closed loop through a sagging battery, a dropped current limit and a push that throws
    the vehicle over."""
    res = subprocess.run(["make", "-s", "-C", str(root / "firmware"), "sanitize"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    libs = [subprocess.run(["gcc", f"-print-file-name=lib{n}.so"], capture_output=True,
                           text=True).stdout.strip() for n in ("asan", "ubsan")]
    env = {**os.environ, "LD_PRELOAD": ":".join(libs),
           "ASAN_OPTIONS": "detect_leaks=0:abort_on_error=1",
           "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1",
           "HIL_BENCH_CORE_LIB": str(root / "firmware/build/sanitize/libhilcore.so")}
    code = RANGE_CODE.format(frames=_extreme_frames(), variants=VARIANTS)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=root, timeout=300)
    assert res.returncode == 0 and "clean" in res.stdout, res.stderr[-2000:]
    assert "runtime error" not in res.stderr and "out of int32" not in res.stderr


def test_the_duty_saturates_instead_of_wrapping():
    """A demand far beyond what the motors give (tilted 7 deg and falling at 1.5 rad/s)
    gives the current limit, a duty within full scale and the SATURATED flag."""
    from hil_bench.plant.sensors import SensorFrame

    p = params_for_run(load_run("paper-delay2", controller="mpc+tdc"))
    core = Core(p)
    for _ in range(3):
        out = core.step(SensorFrame(gyro=-5600, acc_x=1000, acc_z=8130, enc_l=0, enc_r=0))
        assert out.flags & 0x01, out.flags  # still balancing
    assert abs(out.duty[0]) <= 32767 and out.flags & 0x02
    assert abs(out.i_cmd) == pytest.approx(p.i_max)
    assert np.isfinite(out.v_cmd)
