"""Issue 22: the kinematic tilt estimator and the motor-current observer in the core, against
the plant's true pitch and current, their settings, and SIL == HIL lockstep with both on."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from hil_bench.api import run_config
from hil_bench.config import RunConfig, apply_values, load_run
from hil_bench.schema import ConfigError

NEW = {"estimator.kind": "kinematic", "lower.current": "observed"}


def pushed(
    controller: str,
    impulse_ns: float,
    duration: float,
    values: dict,
    predict_delay: int | None = None,
) -> RunConfig:
    """The push scenario (d = 2) with a 0.1 s push of ``impulse_ns`` at 1 s, seed 1."""
    run = load_run(
        "push", controller=controller, duration_s=duration, seed=1, predict_delay=predict_delay
    )
    push = dataclasses.replace(run.scenario.push, force_n=impulse_ns / 0.1)
    run = dataclasses.replace(run, scenario=dataclasses.replace(run.scenario, push=push))
    return apply_values(run, values, "test") if values else run


def est_error_deg(a: np.ndarray) -> float:
    return float(np.degrees(np.max(np.abs(a["est_pitch"] - a["pitch"]))))


def test_the_default_is_todays_estimator_and_lower_layer():
    """kind = "complementary" and current = "commanded" stay the defaults, so every table of
    docs/results.md is reproduced as it is; without the observer i_obs is NaN."""
    cs = load_run("paper-delay2").controller
    assert (cs.estimator.kind, cs.lower.current) == ("complementary", "commanded")
    a = run_config(load_run("paper-delay2", duration_s=1.0), rerun=False).arrays
    assert np.isnan(a["i_obs"]).all()


def test_a_push_no_longer_tilts_the_estimate():
    """A 100 N s push at d = 2 (delay-aware MPC): the complementary filter, compensated by
    the model's x'', is several degrees off; the kinematic estimator, compensated by the
    measured motion, stays within 1 deg of the true pitch."""
    old = run_config(pushed("mpc", 100.0, 4.0, {}, predict_delay=2), rerun=False)
    new = run_config(
        pushed("mpc", 100.0, 4.0, {"estimator.kind": "kinematic"}, predict_delay=2), rerun=False
    )
    assert not old.summary["fell"] and not new.summary["fell"]
    assert est_error_deg(old.arrays) > 3.0
    assert est_error_deg(new.arrays) < 1.0


@pytest.mark.parametrize("scenario", ["paper-nodelay", "paper-delay2", "mismatch"])
def test_the_kinematic_estimator_is_no_worse_on_the_papers_cases(scenario):
    """On the paper's cases (no push) its error stays at or below the complementary
    filter's."""
    old = run_config(load_run(scenario), rerun=False).arrays
    new = run_config(apply_values(load_run(scenario), NEW, "test"), rerun=False).arrays
    assert est_error_deg(new) <= est_error_deg(old) + 0.01


@pytest.mark.parametrize("controller", ["mpc", "mpc+tdc", "hmpc", "hmpc+tdc"])
def test_the_current_observer_follows_the_plants_current(controller):
    """paper-delay2 with the observer in the lower layer: rms error of the observed current
    against the plant's true one within 10 % of the peak current (measured: 0.3-0.4 %)."""
    run = apply_values(load_run("paper-delay2", controller=controller), NEW, "test")
    a = run_config(run, rerun=False).arrays
    rms = float(np.sqrt(np.mean((a["i_obs"] - a["i_l"]) ** 2)))
    assert rms <= 0.1 * float(np.max(np.abs(a["i_l"])))


def test_the_delay_aware_mpc_survives_twice_todays_limit_push():
    """With both, the delay-aware MPC at d = 2 survives 300 N s, over twice today's limit of
    140.6 N s with the complementary filter, which falls there with its estimate far off."""
    old = run_config(pushed("mpc", 300.0, 8.0, {}, predict_delay=2), rerun=False)
    new = run_config(pushed("mpc", 300.0, 8.0, NEW, predict_delay=2), rerun=False)
    assert old.summary["fell"] and est_error_deg(old.arrays) > 5.0
    assert not new.summary["fell"]


def test_the_observer_follows_the_current_through_the_hard_push_ride():
    """hard-push (hmpc, 121 N s) with both: it stands, and the observed current is within
    10 % rms of the peak of the plant's (measured 7.5 %)."""
    res = run_config(apply_values(load_run("hard-push"), NEW, "test"), rerun=False)
    a = res.arrays
    assert not res.summary["fell"]
    rms = float(np.sqrt(np.mean((a["i_obs"] - a["i_l"]) ** 2)))
    assert rms <= 0.1 * float(np.max(np.abs(a["i_l"])))


def test_the_correction_from_the_measured_motion_keeps_the_braking_current():
    """A 280 N s push at d = 0 (the paper's MPC, seed 1): with the observer open loop
    (observer_gain = 0) the braking branch's current runs away from the model and the
    vehicle falls; with the correction it stands. (The float step fell at 240 N s already;
    the fixed-point one, whose exponential saturates, stands there and falls from 260.)"""
    runs = {}
    for gain in (0.0, 0.6):
        run = load_run("push", controller="mpc", delay=0, duration_s=8.0, seed=1)
        push = dataclasses.replace(run.scenario.push, force_n=2800.0)
        run = dataclasses.replace(run, scenario=dataclasses.replace(run.scenario, push=push))
        run = apply_values(run, {**NEW, "lower.observer_gain": gain}, "test")
        runs[gain] = run_config(run, rerun=False).summary["fell"]
    assert runs == {0.0: True, 0.6: False}


def test_an_unknown_estimator_kind_is_one_clear_line(tmp_path):
    (tmp_path / "c.toml").write_text(
        (load_run("push").source.parent.parent / "controller.toml")
        .read_text()
        .replace('kind = "complementary"', 'kind = "kalman"')
    )
    sc = tmp_path / "s.toml"
    sc.write_text(f'controller_settings = "{tmp_path / "c.toml"}"\n')
    with pytest.raises(ConfigError) as e:
        load_run(str(sc))
    assert "estimator.kind" in str(e.value) and "kinematic" in str(e.value)
    assert "\n" not in str(e.value)


def test_kinematic_and_observed_in_lockstep_on_the_virtual_mcu_equal_sil():
    """hmpc+tdc under a 200 N s push with both on, 3 s against the firmware in lockstep:
    the same bits as the host build, the step within the 10 ms period (its cycles are
    printed: docs/controller.md, Cost on the AVR)."""
    if shutil.which("avr-gcc") is None:
        pytest.skip("avr-gcc not installed")
    run = pushed("hmpc+tdc", 200.0, 3.0, NEW)
    hil = run_config(run, target="vmcu", pacing="lockstep", rerun=False)
    sil = run_config(run, rerun=False)
    s = hil.summary
    assert s["completed"] and not s["fell"] and s["deadline_misses"] == 0
    for col in ("pitch", "est_pitch", "duty_l", "duty_r", "tau_cmd", "h_hat"):  # ACTUATE
        assert np.array_equal(hil.arrays[col], sil.arrays[col]), col
    print(f"\nkinematic + observed, hmpc+tdc cycles {s['fw_cycles']}")
    assert s["fw_cycles"]["max"] <= 112_000  # 70 % of the period; over the 96,000 budget


def tilted(controller: str, pitch_deg: float, values: dict) -> RunConfig:
    """paper-delay2 without the rider's lean, 6 s, starting at ``pitch_deg``."""
    run = load_run("paper-delay2", controller=controller, duration_s=6.0)
    sc = dataclasses.replace(
        run.scenario,
        lean=dataclasses.replace(run.scenario.lean, kind="none"),
        initial=dataclasses.replace(run.scenario.initial, pitch_deg=pitch_deg),
    )
    run = dataclasses.replace(run, scenario=sc)
    return apply_values(run, values, "test") if values else run


def test_hmpc_recovers_from_a_16_deg_initial_tilt():
    """With both, hmpc recovers from 16 deg (today it falls from 10): the estimate starts
    near the truth and the lower layer brakes at speed; the observer within 10 % rms."""
    old = run_config(tilted("hmpc", 16.0, {}), rerun=False)
    new = run_config(tilted("hmpc", 16.0, NEW), rerun=False)
    assert old.summary["fell"] and not new.summary["fell"]
    a = new.arrays
    assert abs(float(np.degrees(a["est_pitch"][0] - a["pitch"][0]))) < 1.0
    rms = float(np.sqrt(np.mean((a["i_obs"] - a["i_l"]) ** 2)))
    assert rms <= 0.1 * float(np.max(np.abs(a["i_l"])))
