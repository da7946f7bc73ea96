"""A firmware team's tests against hil-bench (docs/testing.md): run them with

    pytest --hil-target vmcu                     # our firmware in the virtual MCU (default)
    pytest --hil-target vmcu --hil-elf my.elf    # yours, speaking docs/protocol.md
    pytest --hil-port /dev/ttyACM0               # a board: the hardware tests too
"""

import pytest

from hil_bench.link import HelloRequest, MsgType


@pytest.mark.hil_scenario("push", duration=3.0)
def test_the_rider_stays_up_through_a_push(hil_run):
    hil_run().assert_ok(max_pitch_deg=5.0)


@pytest.mark.hil_scenario("paper-delay2", duration=2.0)
@pytest.mark.hil_scenario("lean-step", duration=2.0)
def test_it_stays_up_in_each_scenario(hil_run):
    res = hil_run()
    assert not res.summary["fell"], res.summary


def test_without_control_it_falls(hil_run):
    res = hil_run("paper-nodelay", controller="none", duration=2.0)
    assert res.summary["fell"] and res.summary["fall_time_s"] < 2.0


RIDE = [  # events as a scenario's [[events]] tables (docs/scenarios.md)
    {"t": 1.0, "push": {"force_n": 300.0, "duration_s": 0.1}},
    {"t": 2.0, "fault": {"kind": "gyro_bias", "value_dps": 2.0}},
    {"t": 2.5, "fault": {"kind": "motor_weak", "factor": 0.6, "side": "left"}},
]


def test_it_rides_through_a_gyro_bias_step_and_a_weak_motor(hil_run):
    res = hil_run("paper-delay2", duration=5.0, events=RIDE,
                  expect={"fell": False, "recovered_within_s": {"le": 1.5}})
    res.assert_ok(max_pitch_deg=5.0)  # fails on a FAIL of the expectations too


def test_a_200_ms_link_loss_engages_the_failsafe_in_time(hil_run):
    # scripted.toml: a push, a gyro bias step, a weak motor, a 200 ms link loss at 5 s.
    # A link loss needs real time; a SIL run skips it and its failsafe expectation.
    res = hil_run("scripted", pacing="realtime", duration=6.0,
                  expect={"fell": False, "failsafe_within_ms": {"le": 60.0},
                          "recovered_within_s": {"le": 1.5}})
    assert not [r for r in res.summary["expectations"] if r["result"] == "FAIL"], res.summary


def test_the_firmware_says_hello(hil_vmcu):
    hil_vmcu.link.send(HelloRequest())
    hello = hil_vmcu.link.expect(MsgType.HELLO, timeout=2.0, version=1)
    assert hello.f_cpu == 16_000_000


@pytest.mark.hardware
def test_on_the_board(hil_run):
    hil_run("push", duration=3.0).assert_ok()
