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


def test_the_firmware_says_hello(hil_vmcu):
    hil_vmcu.link.send(HelloRequest())
    hello = hil_vmcu.link.expect(MsgType.HELLO, timeout=2.0, version=1)
    assert hello.f_cpu == 16_000_000


@pytest.mark.hardware
def test_on_the_board(hil_run):
    hil_run("push", duration=3.0).assert_ok()
