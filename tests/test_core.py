"""The C controller core through its host build: layout, model, inverse dynamics, sanitizers."""

import ast
import ctypes
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil_bench.config import load_run
from hil_bench.core import Abi, Core, load_lib
from hil_bench.link.protocol import Flag
from hil_bench.params import params_for_run
from hil_bench.plant import Plant
from hil_bench.plant.dynamics import make_deriv
from hil_bench.plant.sensors import SensorFrame


def zero(t: float) -> float:
    return 0.0


def test_struct_layouts_match_the_library():
    lib = load_lib()
    abi = Abi()
    lib.hil_core_abi(ctypes.byref(abi))
    from hil_bench.core import Output, Params, Sensor

    assert (abi.params, abi.sensor, abi.output) == (
        ctypes.sizeof(Params),
        ctypes.sizeof(Sensor),
        ctypes.sizeof(Output),
    )


def test_every_field_offset_and_constant_is_checked_against_the_core():
    """Sizes alone miss two fields of one type swapped: the layout check compares each
    field's name, offset and size with the compiled core's, and the shared constants."""
    from hil_bench.core import CONSTANTS, MIRRORS, Params, c_fields, check_layout, py_fields

    lib = load_lib()
    check_layout(lib, "core")  # the real mirrors agree
    assert [f[0] for f in c_fields(lib, 0)] == [n for n, _ in Params._fields_]
    fields = list(Params._fields_)
    i, j = fields.index(("k_pitch", ctypes.c_float)), fields.index(("k_rate", ctypes.c_float))
    fields[i], fields[j] = fields[j], fields[i]
    swapped = type("Params", (ctypes.Structure,), {"_fields_": fields})
    assert ctypes.sizeof(swapped) == ctypes.sizeof(Params)  # a size check would pass
    assert py_fields(swapped) != py_fields(Params)
    with pytest.raises(RuntimeError, match="k_rate"):
        check_layout(lib, "core", {**MIRRORS, 0: swapped})
    with pytest.raises(RuntimeError, match="HIL_DUTY_FULL_SCALE"):
        check_layout(lib, "core", constants={**CONSTANTS, "HIL_DUTY_FULL_SCALE": 32768})


def test_the_binding_imports_nothing_that_assembles_parameters():
    """core.py is the ctypes binding, a leaf: no import (at the top or in a function) of
    the QP's design or of the parameters' assembly, which import it (no circle), and of
    config only the constants its layout check compares."""
    import hil_bench.core

    tree = ast.parse(Path(hil_bench.core.__file__).read_text())
    froms = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    modules = {n.module for n in froms} | {a.name for n in ast.walk(tree)
                                           if isinstance(n, ast.Import) for a in n.names}
    assert not modules & {"hil_bench.hmpc", "hil_bench.params"}
    assert not any(n.module == "hil_bench" and any(a.name in ("hmpc", "params")
                                                   for a in n.names) for n in froms)
    from_config = {a.name for n in froms if n.module == "hil_bench.config" for a in n.names}
    assert from_config <= {"MAX_DELAY", "QP_MAX_BLOCKS"}


def _plant_accel(pp, state, tau):
    """The Python plant's x'', th'' at `state` with the summed motor torque `tau`."""
    i = math.copysign(math.sqrt(abs(tau) / (2 * pp.motor.K)), tau)  # series: tau = 2 K i|i|
    x, th, xd, thd = state
    d = make_deriv(pp.mech, pp.motor, zero, zero)(0.0, (x, th, xd, thd, i, i), 0.0, 0.0)
    return d[2], d[3]


def test_c_model_agrees_with_the_python_plant():
    """Two independent codings of the same physics (C float, Python double)."""
    run = load_run("paper-nodelay")
    core, pp = Core(params_for_run(run)), Plant(run).params
    rng = np.random.default_rng(0)
    for _ in range(50):
        s = (0.0, *rng.uniform([-0.4, -2, -3], [0.4, 2, 3]))
        tau = float(rng.uniform(-200, 200))
        fx, bx, f, b = core.model_affine(s)
        xdd, thdd = _plant_accel(pp, s, tau)
        assert fx + bx * tau == pytest.approx(xdd, rel=1e-4, abs=1e-4)
        assert f + b * tau == pytest.approx(thdd, rel=1e-4, abs=1e-4)


def test_upper_layer_torque_gives_the_pitch_acceleration_it_asked_for():
    """Inverse dynamics: at the predicted state, the torque the MPC demands produces, in the
    plant model, the desired pitch acceleration (within 0.5 %: the core carries its model
    from the estimate to the prediction by the upright gradient)."""
    run = load_run("paper-nodelay", controller="mpc")
    core, plant = Core(params_for_run(run)), Plant(run)
    plant.y = (0.0, math.radians(3.0), 0.2, 0.1, 0.0, 0.0)
    checked = 0
    for _ in range(30):
        out = core.step(plant.sense())
        pred = (0.0, out.pred_pitch, out.pred_speed, out.pred_rate)
        _, thdd = _plant_accel(plant.params, pred, out.tau_mpc)
        assert thdd == pytest.approx(out.accel_des, rel=5e-3, abs=1e-3)
        checked += abs(out.accel_des) > 0.1
        plant.advance(out.duty[0], out.duty[1])
    assert checked > 10


def test_mode_none_gives_zero_duty_and_tilt_cutoff_stops_motors():
    run = load_run("paper-nodelay", controller="none")
    core = Core(params_for_run(run))
    f = SensorFrame(gyro=500, acc_x=-800, acc_z=8000, enc_l=0, enc_r=0)
    for _ in range(5):
        out = core.step(f)
        assert tuple(out.duty) == (0, 0) and out.flags == 0
    core = Core(params_for_run(load_run("paper-nodelay", controller="mpc+tdc")))
    out = core.step(SensorFrame(gyro=0, acc_x=0, acc_z=8192, enc_l=0, enc_r=0))
    assert out.flags & Flag.BALANCING
    tilted = SensorFrame(gyro=0, acc_x=-4000, acc_z=4000, enc_l=0, enc_r=0)  # 45 deg
    core = Core(params_for_run(load_run("paper-nodelay", controller="mpc+tdc")))
    out = core.step(tilted)
    assert out.flags & Flag.TILT_CUTOFF and tuple(out.duty) == (0, 0)


def test_reset_forgets_history_but_keeps_the_vehicle_estimates():
    run = load_run("paper-delay2")
    frames = [
        SensorFrame(gyro=100 * k, acc_x=-50 * k, acc_z=8190, enc_l=3 * k, enc_r=3 * k)
        for k in range(20)
    ]
    core = Core(params_for_run(run))
    for f in frames:
        out = core.step(f)
    pitch_before, speed_before = out.pitch, out.speed
    assert out.h_hat != 0.0
    core.reset()
    # the next frame after a gap: the wheels turned meanwhile, the vehicle accelerates hard
    jumped = SensorFrame(gyro=0, acc_x=-3000, acc_z=8000, enc_l=5000, enc_r=5000)
    out = core.step(jumped)
    assert out.h_hat == 0.0  # TDC starts over
    assert out.speed == speed_before  # no speed spike from the encoder counts of the gap
    assert out.pitch == pitch_before  # not re-initialised from one raw sample
    fresh = Core(params_for_run(run)).step(jumped)
    # power-up; the fixed-point arctangent is good to 1e-5 rad (its division has 15 bits)
    assert fresh.pitch == pytest.approx(math.atan2(3000, 8000), abs=1e-5)


def test_sanitizer_build_runs_every_scenario_clean(root):
    """ASan + UBSan host build of the core, loaded into a SIL run of each scenario."""
    res = subprocess.run(
        ["make", "-s", "-C", str(root / "firmware"), "sanitize"], capture_output=True, text=True
    )
    assert res.returncode == 0, res.stderr
    asan = subprocess.run(
        ["gcc", "-print-file-name=libasan.so"], capture_output=True, text=True
    ).stdout.strip()
    ubsan = subprocess.run(
        ["gcc", "-print-file-name=libubsan.so"], capture_output=True, text=True
    ).stdout.strip()
    code = (
        "from hil_bench.config import list_scenarios, load_run\n"
        "from hil_bench.api import run_config\n"
        "for n in list_scenarios():\n"
        "    for c in ('none', 'mpc', 'mpc+tdc'):\n"
        "        run_config(load_run(n, controller=c, duration_s=2.0))\n"
        "print('clean')\n"
    )
    env = {
        **os.environ,
        "LD_PRELOAD": f"{asan}:{ubsan}",
        "ASAN_OPTIONS": "detect_leaks=0:abort_on_error=1",
        "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1",
        "HIL_BENCH_CORE_LIB": str(root / "firmware/build/sanitize/libhilcore.so"),
    }
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=root, timeout=300
    )
    assert res.returncode == 0 and "clean" in res.stdout, res.stderr[-2000:]
    assert "runtime error" not in res.stderr


def test_params_hash_agrees_between_python_and_c():
    from hil_bench.params import params_hash

    lib = load_lib()
    hashes = set()
    for name in ("paper-delay2", "paper-nodelay", "mismatch"):
        for mode in ("none", "mpc+tdc"):
            p = params_for_run(load_run(name, controller=mode))
            assert lib.hil_params_hash(ctypes.byref(p)) == params_hash(p)
            hashes.add(params_hash(p))
    assert len(hashes) == 4  # mode and delay change it; the plant-only mismatch does not


@pytest.mark.parametrize("deg", [0.0, 3.0, -7.0, 30.0, -44.0, 46.0, 89.0, 120.0, -135.0, 179.0])
def test_the_cores_own_atan2_gives_the_start_up_pitch(deg):
    """At power-up the accelerometer alone gives the pitch, by the core's atan2 of basic
    float operations (the same bits on the AVR): within float precision of the true angle."""
    core = Core(params_for_run(load_run("paper-nodelay")))
    th = math.radians(deg)
    out = core.step(SensorFrame(gyro=0, acc_x=round(-8000 * math.sin(th)),
                                acc_z=round(8000 * math.cos(th)), enc_l=0, enc_r=0))
    want = math.atan2(8000 * math.sin(th), 8000 * math.cos(th))
    assert out.pitch == pytest.approx(want, abs=2e-4)  # the counts' rounding: 1/8000 rad


def test_the_cores_sine_and_cosine_hold_far_from_upright():
    """The model's trig from basic operations (half angles past 0.5 rad) against the
    plant's, at pitches up to 80 deg."""
    run = load_run("paper-nodelay")
    core, pp = Core(params_for_run(run)), Plant(run).params
    for th in np.radians([-80.0, -45.0, -29.0, 0.3, 35.0, 60.0, 80.0]):
        fx, bx, f, b = core.model_affine((0.0, float(th), 0.5, -0.4))
        xdd, thdd = _plant_accel(pp, (0.0, float(th), 0.5, -0.4), 10.0)
        assert fx + bx * 10.0 == pytest.approx(xdd, rel=1e-5, abs=1e-5)
        assert f + b * 10.0 == pytest.approx(thdd, rel=1e-5, abs=1e-5)
