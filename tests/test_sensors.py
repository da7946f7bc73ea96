"""Sensor models: raw integers, quantisation, saturation, seeding; the timing rule."""

import math

import pytest

from hil_bench.config import load_run
from hil_bench.plant import Plant
from hil_bench.plant.sensors import STANDARD_G, Sensors


def quiet_sensors(seed: int = 1) -> Sensors:
    run = load_run("paper-nodelay", seed=seed)
    s = Sensors(run, Plant(run).params.mech)
    s.gyro_noise = s.acc_noise = s.gyro_bias = 0.0
    return s


def test_gyro_quantises_to_lsb_and_saturates_at_int16():
    s = quiet_sensors()
    rate = math.radians(10.0)
    f = s.sample((0.0, 0.0, 0.0, rate, 0.0, 0.0), 0.0, 0.0)
    assert f.gyro == round(10.0 * 65.5)
    f = s.sample((0.0, 0.0, 0.0, math.radians(2000.0), 0.0, 0.0), 0.0, 0.0)
    assert f.gyro == 32767
    f = s.sample((0.0, 0.0, 0.0, -math.radians(2000.0), 0.0, 0.0), 0.0, 0.0)
    assert f.gyro == -32768


def test_accelerometer_at_rest_reads_gravity_in_body_axes():
    s = quiet_sensors()
    th = math.radians(5.0)
    f = s.sample((0.0, th, 0.0, 0.0, 0.0, 0.0), 0.0, 0.0)
    g = s.g / STANDARD_G * s.acc_lsb
    assert f.acc_x == round(-g * math.sin(th))
    assert f.acc_z == round(g * math.cos(th))
    assert math.atan2(-f.acc_x, f.acc_z) == pytest.approx(th, abs=2e-4)


def test_accelerometer_sees_axle_acceleration():
    s = quiet_sensors()
    f = s.sample((0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 2.0, 0.0)  # x'' = 2 m/s^2, upright
    assert f.acc_x == round(2.0 / STANDARD_G * s.acc_lsb)


def test_encoder_counts_wheel_relative_to_body():
    s = quiet_sensors()
    r, cpr = s.r, 4096
    f = s.sample((2 * math.pi * r, 0.0, 0.0, 0.0, 0.0, 0.0), 0.0, 0.0)  # one revolution
    assert f.enc_l == f.enc_r == cpr
    f = s.sample((0.0, 0.1, 0.0, 0.0, 0.0, 0.0), 0.0, 0.0)  # body tilts, wheel still
    assert f.enc_l == math.floor(-0.1 * cpr / (2 * math.pi))


def test_noise_is_seeded():
    def frames(seed):
        run = load_run("paper-nodelay", seed=seed)
        p = Plant(run)
        return [p.sense() for _ in range(50)]

    assert frames(7) == frames(7)
    assert frames(7) != frames(8)
    gyros = {f.gyro for f in frames(7)}
    assert len(gyros) > 3  # noise really is there (bias + white noise at rest)


@pytest.mark.parametrize("delay", [0, 1, 2, 4])
def test_command_from_sample_k_acts_from_k_plus_1_plus_d(delay):
    plant = Plant(load_run("paper-nodelay", delay=delay, duration_s=1.0))
    acting = []
    for k in range(8):
        plant.advance(1000 if k == 2 else 0, 0)  # the command computed from SENSOR 2
        acting.append(plant.duty_acting[0])  # what acts over [t_k, t_k+1)
    assert acting.index(1000) == 2 + 1 + delay
    assert acting.count(1000) == 1  # held for exactly one period
