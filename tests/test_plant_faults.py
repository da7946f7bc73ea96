"""Plant faults: each kind changes the raw sensors or the motors as docs/faults.md says."""

import math

import numpy as np
import pytest

from hil_bench.config import apply_values, load_run
from hil_bench.plant import Plant
from hil_bench.plant.faults import KINDS, LINK_BIT, ActiveFaults, FaultSpec
from hil_bench.plant.sensors import Sensors

LSB = 65.5  # gyro LSB per deg/s (vehicle.toml)
ACC_LSB = 8192.0


def quiet(seed: int = 1) -> Sensors:
    run = load_run("paper-nodelay", seed=seed)
    s = Sensors(run, Plant(run).params.mech)
    s.gyro_noise = s.acc_noise = s.gyro_bias = 0.0
    return s


def with_fault(s: Sensors, spec: FaultSpec) -> None:
    faults = ActiveFaults()
    faults.start(spec)
    s.effects = faults.sensor


def state(rate_dps: float = 0.0, pitch_deg: float = 0.0, x: float = 0.0) -> tuple:
    return (x, math.radians(pitch_deg), 0.0, math.radians(rate_dps), 0.0, 0.0)


def test_gyro_bias_adds_its_value_before_rounding():
    s = quiet()
    with_fault(s, FaultSpec("gyro_bias", value_dps=2.5))
    assert s.sample(state(10.0), 0.0, 0.0).gyro == round(12.5 * LSB)


def test_gyro_noise_has_its_rms_and_leaves_the_normal_noise_alone():
    run = load_run("paper-nodelay", seed=4)
    mech = Plant(run).params.mech
    a, b = Sensors(run, mech), Sensors(run, mech)
    with_fault(b, FaultSpec("gyro_noise", std_dps=3.0))
    diff = np.array([b.sample(state(), 0.0, 0.0).gyro - a.sample(state(), 0.0, 0.0).gyro
                     for _ in range(4000)]) / LSB
    assert diff.std() == pytest.approx(3.0, rel=0.06)
    assert abs(diff.mean()) < 0.15


def test_gyro_saturation_clips_at_the_smaller_full_scale():
    s = quiet()
    with_fault(s, FaultSpec("gyro_saturation", full_scale_dps=50.0))
    assert s.sample(state(80.0), 0.0, 0.0).gyro == round(50.0 * LSB)
    assert s.sample(state(-80.0), 0.0, 0.0).gyro == -round(50.0 * LSB)
    assert s.sample(state(20.0), 0.0, 0.0).gyro == round(20.0 * LSB)


def test_stuck_gyro_and_accelerometer_repeat_their_last_reading():
    s = quiet()
    before = s.sample(state(7.0, pitch_deg=3.0), 0.0, 0.0)
    faults = ActiveFaults()
    faults.start(FaultSpec("gyro_stuck"))
    faults.start(FaultSpec("accel_stuck"))
    s.effects = faults.sensor
    after = s.sample(state(-20.0, pitch_deg=-9.0), 0.0, 0.0)
    assert (after.gyro, after.acc_x, after.acc_z) == (before.gyro, before.acc_x, before.acc_z)


def test_accel_saturation_clips_both_axes():
    s = quiet()
    with_fault(s, FaultSpec("accel_saturation", full_scale_g=0.5))
    f = s.sample(state(pitch_deg=0.0), 3.0 * 9.80665, 0.0)  # 3 g forward, 1 g up
    assert (f.acc_x, f.acc_z) == (round(0.5 * ACC_LSB), round(0.5 * ACC_LSB))


def encoder_counts(spec: FaultSpec | None, n: int = 200) -> np.ndarray:
    """Counts of both encoders while the axle rolls forward 2 mm a sample, fault from the
    10th sample on."""
    s = quiet()
    out = []
    for k in range(n):
        if k == 10 and spec is not None:
            with_fault(s, spec)
        f = s.sample(state(x=0.002 * k), 0.0, 0.0)
        out.append((f.enc_l, f.enc_r))
    return np.array(out)


def test_encoder_dropout_freezes_the_counts_and_the_loss_stays_after_it_ends():
    clean = encoder_counts(None)
    left = encoder_counts(FaultSpec("encoder_dropout", side="left"))
    assert np.all(left[10:, 0] == clean[9, 0])  # frozen at its last count
    assert np.array_equal(left[:, 1], clean[:, 1])  # the other side counts on
    s = quiet()
    faults = ActiveFaults()
    spec = FaultSpec("encoder_dropout")
    for k in range(30):
        if k == 10:
            faults.start(spec)
        if k == 20:
            faults.end(spec)
        s.effects = faults.sensor if faults.sensor.any else None
        last = s.sample(state(x=0.002 * k), 0.0, 0.0)
    lost = clean[19, 0] - clean[9, 0]
    assert last.enc_l == clean[29, 0] - lost  # the MCU's counter missed those edges


def test_encoder_miscount_loses_the_given_share_of_edges():
    clean = encoder_counts(None, 400)
    half = encoder_counts(FaultSpec("encoder_miscount", loss=0.25), 400)
    true, counted = clean[-1] - clean[9], half[-1] - half[9]
    assert counted / true == pytest.approx(0.75, abs=0.03)


def plant(values: dict | None = None) -> Plant:
    run = load_run("paper-nodelay")
    return Plant(apply_values(run, values or {}, "test"))


def drive(p: Plant, duty: int, periods: int) -> None:
    for _ in range(periods):
        p.sense()
        p.advance(duty, duty)


def test_motor_weak_scales_that_motors_torque():
    p = plant()
    p.y = (0.0, 0.0, 0.0, 0.0, 50.0, 50.0)
    nominal = p.motor_torque()
    p.start_fault(FaultSpec("motor_weak", factor=0.5, side="left"))
    assert p.motor_torque() == pytest.approx(0.75 * nominal)
    assert p.columns()["active_faults"] == 1 << KINDS["motor_weak"].bit


def test_a_dead_motor_carries_no_current():
    p = plant()
    p.start_fault(FaultSpec("motor_dead", side="right"))
    drive(p, 8000, 10)
    il, ir = p.y[4], p.y[5]
    assert ir == 0.0 and abs(il) > 1.0
    assert p.motor_torque() == pytest.approx(p.params.motor.K * il * abs(il))


@pytest.mark.parametrize(("spec", "config"), [
    (FaultSpec("battery_sag", v_bat=30.0), {"driver.v_bat": 30.0}),
    (FaultSpec("current_limit", i_max=20.0), {"driver.i_max": 20.0}),
])
def test_battery_sag_and_current_limit_act_as_that_vehicle_would(spec, config):
    faulty, changed = plant(), plant(config)
    faulty.start_fault(spec)
    drive(faulty, 12000, 20)
    drive(changed, 12000, 20)
    assert faulty.y == changed.y  # the same bits as a vehicle built so


def test_current_limit_holds_the_current():
    p = plant()
    p.start_fault(FaultSpec("current_limit", i_max=20.0, side="left"))
    drive(p, 20000, 20)
    assert abs(p.y[4]) == pytest.approx(20.0) and abs(p.y[5]) > 20.0


def test_faults_end_and_the_mask_follows():
    p = plant()
    bias = FaultSpec("gyro_bias", value_dps=1.0)
    p.start_fault(bias)
    p.faults.link = True
    assert p.columns()["active_faults"] == (1 << KINDS["gyro_bias"].bit) | (1 << LINK_BIT)
    p.end_fault(bias)
    p.faults.link = False
    assert p.columns()["active_faults"] == 0
    assert p.sensors.effects is None


def test_bits_are_distinct_and_fit_the_column():
    bits = [k.bit for k in KINDS.values()] + [LINK_BIT]
    assert len(set(bits)) == len(bits) and max(bits) < 16
