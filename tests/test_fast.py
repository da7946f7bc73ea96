"""The fast scenarios (fast-500, 500 Hz; fast-1000, 1 kHz): their rate, plant step and gains
come from [set]; their firmware is built for the period; the plant keeps its accuracy; SIL
stays up; lockstep HIL equals SIL."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hil_bench.codegen import target_header
from hil_bench.config import ConfigError, Lean, Push, load_run
from hil_bench.link.protocol import ErrorCode
from hil_bench.plant.disturbance import disturbance_params
from hil_bench.plant.dynamics import constants, mechanical_energy, rk4_step
from hil_bench.plant.plant import PlantParams

ROOT = Path(__file__).resolve().parent.parent


def design_gains():
    """scripts/design_gains.py as a module (scripts/ is not a package)."""
    spec = importlib.util.spec_from_file_location("design_gains",
                                                  ROOT / "scripts" / "design_gains.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


FAST = {"fast-500": 500.0, "fast-1000": 1000.0}  # the scenario and the rate it says


@pytest.fixture(scope="module", params=list(FAST))
def fast(request):
    return load_run(request.param)


def period_cycles(rate_hz: float) -> str:
    """The firmware's HIL_PERIOD_CYCLES line for ``rate_hz`` at 16 MHz."""
    return f"#define HIL_PERIOD_CYCLES {16_000_000 // int(rate_hz)}ul"


def test_fast_runs_at_its_rate_with_the_delay_it_says(fast):
    rate = FAST[fast.name]
    assert fast.vehicle.sampling.rate_hz == rate and fast.vehicle.sampling.substeps == 1
    assert fast.scenario.delay == 6 and fast.tdc_delay == 6  # 12 ms / 6 ms: HIL_MAX_DELAY
    assert fast.scenario.lean.kind == "eq32" and fast.scenario.controller.mode == "mpc+tdc"
    assert fast.steps == 10 * rate
    assert period_cycles(rate) in target_header(fast, 500_000, "test")


def test_fast_gains_are_design_gains_for_its_rate(fast):
    """The [set] values are what scripts/design_gains.py gives for its rate (4 digits), and
    the filter weights keep controller.toml's time constants."""
    dg = design_gains()
    base = load_run("paper-nodelay")
    rate = FAST[fast.name]
    k, _, _ = dg.design(np.radians(2.0), 0.2, 0.5, 5.0, period=1.0 / rate)
    want = dg.set_values(rate, k, base)
    got = {"sampling.rate_hz": fast.vehicle.sampling.rate_hz,
           "mpc.k_pitch": fast.controller.mpc.k_pitch, "mpc.k_rate": fast.controller.mpc.k_rate,
           "mpc.k_speed": fast.controller.mpc.k_speed,
           "estimator.speed_alpha": fast.controller.estimator.speed_alpha,
           "tdc.alpha": fast.controller.tdc.alpha}
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-3), key
    # (1 - a)^(samples per second) is the same: the same time constant at either rate
    for key, a100 in (("estimator.speed_alpha", 0.3), ("tdc.alpha", 0.2)):
        assert (1 - got[key]) ** rate == pytest.approx((1 - a100) ** 100, rel=1e-2), key


def test_design_gains_writes_the_set_table(tmp_path, capsys):
    dg = design_gains()
    sc = tmp_path / "sc.toml"
    sc.write_text('delay = 1\n[set]\n"mpc.k_pitch" = 1.0  # keep me\n[lean]\nkind = "eq32"\n')
    assert dg.main(["--rate", "200", "--write", str(sc)]) == 0
    text = sc.read_text()
    assert '"mpc.k_pitch" = ' in text and "# keep me" in text and text.count("k_pitch") == 1
    run = load_run(str(sc))
    assert run.vehicle.sampling.rate_hz == 200.0 and run.controller.mpc.k_pitch > 100.0
    assert run.scenario.lean.kind == "eq32"
    assert "200 Hz" in capsys.readouterr().out
    again = text
    dg.main(["--rate", "200", "--write", str(sc)])
    assert sc.read_text() == again  # the same values in place: nothing else changes
    bare = tmp_path / "bare.toml"
    bare.write_text("delay = 0\n")
    dg.main(["--rate", "500", "--write", str(bare)])
    assert load_run(str(bare)).vehicle.sampling.rate_hz == 500.0


def test_design_gains_puts_back_a_file_it_would_break(tmp_path):
    dg = design_gains()
    sc = tmp_path / "sc.toml"
    sc.write_text('[set]\n"mpc.k_pich" = 1.0\n')  # already wrong: it cannot load after
    with pytest.raises(ConfigError, match="k_pich"):
        dg.write_scenario(sc, {"mpc.k_pitch": 150.0})
    assert sc.read_text() == '[set]\n"mpc.k_pich" = 1.0\n'


def test_the_plant_keeps_its_accuracy_at_the_fast_step(fast):
    """tests/test_dynamics.py's standard (energy drift < 1e-6 of the motion's energy range
    over 10 s, frictionless, no torque) at the scenario's RK4 step; it is not longer than
    the 100 Hz scenarios' one."""
    pp = PlantParams.from_run(fast)
    h = pp.period / pp.substeps
    base = PlantParams.from_run(load_run("paper-delay2"))
    assert h <= base.period / base.substeps
    mech = dataclasses.replace(pp.mech, b_m=0.0, b_w=0.0)
    c, d = constants(mech, pp.motor), disturbance_params(Lean(), 0.0, Push(force_n=0.0))
    y = (0.0, 0.3, 0.0, 0.0, 0.0, 0.0)
    e0, scale, worst = mechanical_energy(mech, y), 2 * mech.M * mech.g * mech.l, 0.0
    for k in range(int(round(10.0 / h))):
        y = rk4_step(k * h, y, h, 0.0, 0.0, c, d)
        worst = max(worst, abs(mechanical_energy(mech, y) - e0))
    assert worst / scale < 1e-6


def test_fast_stays_up_in_sil_for_its_duration(fast):
    """The whole scenario (10 s of the eq. 32 lean) in SIL, the gains and weights of its
    rate: every step ran and the vehicle stayed up, within a few degrees."""
    from hil_bench.api import run_config

    s = run_config(fast, rerun=False).summary
    assert s["completed"] and not s["fell"] and s["steps"] == 10 * FAST[fast.name]
    assert s["max_abs_pitch_deg"] < 3.0, s["max_abs_pitch_deg"]


def test_fast_in_lockstep_on_the_virtual_mcu_equals_sil(fast):
    """2 s of the scenario against the firmware built for its rate, in lockstep: it stays
    up and the bits equal a SIL run's. The lockstep bench waits for every answer, so a
    control step longer than the period shows only as the firmware's STEP_OVERRUN in
    STATUS."""
    if shutil.which("avr-gcc") is None:
        pytest.skip("avr-gcc not installed")
    from hil_bench.api import run_config

    cfg = dataclasses.replace(fast, scenario=dataclasses.replace(fast.scenario, duration_s=2.0))
    hil = run_config(cfg, target="vmcu", pacing="lockstep", rerun=False)
    sil = run_config(cfg)
    s = hil.summary
    rate = FAST[fast.name]
    assert s["completed"] and not s["fell"] and s["steps"] == 2 * rate
    assert s["deadline_misses"] == 0 and s["rate_hz"] == rate
    for col in ("pitch", "duty_l", "duty_r", "tau_cmd"):
        assert np.array_equal(hil.arrays[col], sil.arrays[col]), col
    overran = s["fw_cycles"]["max"] > 16_000_000 / rate
    assert (s["mcu_status"]["error"] == ErrorCode.STEP_OVERRUN) == overran, s["mcu_status"]
    built = Path(s["firmware"]["elf"]).parent / "target_gen.h"  # the ELF that ran
    assert period_cycles(rate) in built.read_text()


def test_a_step_too_long_for_the_period_in_real_time_says_so(tmp_path, run_cli):
    """fast-1000 in real time at 2,000,000 baud: the paper's step (0.9 ms in fixed point) and
    the frames (0.28 ms) do not fit 1 ms, so every answer comes late; after 2 s the run ends
    (exit 1) saying that, not that the link is dead."""
    if shutil.which("avr-gcc") is None:
        pytest.skip("avr-gcc not installed")
    r = run_cli("run", "--scenario", "fast-1000", "--baud", "2000000", "--duration", "3",
                "--quiet", "--out", str(tmp_path / "run"))
    summary = tmp_path / "run" / "summary.json"
    assert summary.exists()  # what it recorded is kept
    if r.returncode == 0:
        # On a loaded machine the virtual MCU falls behind and re-anchors its clock, which
        # can put a rare answer in time and restart the 2 s count: the run then ends at its
        # duration, and its summary still lays (nearly) every miss at the firmware's door.
        s = json.loads(summary.read_text())
        assert s["deadline_misses"] >= 0.9 * s["steps"], s
        assert s["late_replies"]["mcu"] >= 0.9 * s["deadline_misses"], s["late_replies"]
        return
    assert r.returncode == 1, r.stdout + r.stderr
    assert "every ACTUATE for 2 s came after its deadline" in r.stderr, r.stderr
    assert "the period is 1 ms" in r.stderr
