"""docs/own-firmware.md is true: its worked SENSOR frames decode (hil_bench.link.protocol)
to what the plant's sensor model gives at their states, and the conventions it states
(signs, scales, the accelerometer's g, the duty's sign and scale) hold in the plant."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from hil_bench.config import load_run
from hil_bench.link.protocol import DUTY_FULL_SCALE, Sensor, cobs_decode, decode_frame
from hil_bench.plant import Plant
from hil_bench.plant.sensors import STANDARD_G, SensorFrame

DOC = Path(__file__).resolve().parent.parent / "docs" / "own-firmware.md"


def quiet_plant() -> Plant:
    """A plant of the push scenario (no lean) whose sensors have no noise and no bias."""
    p = Plant(load_run("push"))
    s = p.sensors
    s.gyro_noise, s.acc_noise, s.gyro_bias = 0.0, 0.0, 0.0
    return p


def sense_at(x: float = 0.0, pitch_deg: float = 0.0, rate_dps: float = 0.0) -> SensorFrame:
    """What the sensors read at this state, at rest otherwise and with the motors off."""
    p = quiet_plant()
    p.y = (x, math.radians(pitch_deg), 0.0, math.radians(rate_dps), 0.0, 0.0)
    xdd, thdd = p.accelerations()
    return p.sensors.sample(p.y, xdd, thdd)


def pairs(line: str) -> dict[str, float]:
    return {k: float(v) for k, v in re.findall(r"(\w+)=(-?[\d.]+)", line)}


def worked_frames() -> list[dict[str, str]]:
    """The doc's worked frames: each code block with state, values, raw and wire lines."""
    blocks = []
    for block in re.findall(r"```\n(state .*?)```", DOC.read_text(), re.S):
        lines = dict(ln.split(None, 1) for ln in block.strip().splitlines())
        blocks.append(lines)
    return blocks


def test_the_doc_has_an_upright_and_a_5_deg_forward_frame():
    assert sorted(pairs(b["state"])["pitch_deg"] for b in worked_frames()) == [0.0, 5.0]


@pytest.mark.parametrize("block", worked_frames(), ids=lambda b: b["state"].split()[0])
def test_each_worked_frame_decodes_to_the_plants_sensor_values(block):
    state, values = pairs(block["state"]), pairs(block["values"])
    wire = bytes.fromhex(block["wire"])
    assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1]
    assert cobs_decode(wire[:-1]) == bytes.fromhex(block["raw"].replace("|", ""))
    frame = decode_frame(wire[:-1])
    assert frame.seq == state["seq"] and isinstance(frame.msg, Sensor)
    msg = frame.msg
    assert msg.t_us == state["t_us"]
    assert {k: getattr(msg, k) for k in values} == values  # the values line says the bytes
    f = sense_at(pitch_deg=state["pitch_deg"])
    assert (msg.gyro, msg.acc_x, msg.acc_z, msg.enc_l, msg.enc_r) == (
        f.gyro, f.acc_x, f.acc_z, f.enc_l, f.enc_r)


def test_the_accelerometer_reads_standard_g_while_the_dynamics_use_table_1s():
    run = load_run("push")
    g, lsb = Plant(run).params.mech.g, run.vehicle.sensors.accel.lsb_per_g
    assert g == 10.0 and STANDARD_G == 9.80665  # Table 1's g; a g of the accelerometer
    upright = sense_at()
    assert upright.acc_z == round(lsb * g / STANDARD_G) == 8354 and upright.acc_x == 0
    text = DOC.read_text()
    assert "**8354**" in text and "g = 10 m/s^2" in text and "9.80665" in text


def test_the_signs_and_scales_the_doc_states_hold_in_the_plant():
    run = load_run("push")
    s = run.vehicle.sensors
    text, proto = DOC.read_text(), (DOC.parent / "protocol.md").read_text()
    for stated in (f"{s.gyro.lsb_per_dps:g} LSB/(deg/s)", f"{s.accel.lsb_per_g:g} LSB/g",
                   f"cpr = {s.encoder.cpr}", f"{s.accel.height_m:g} m above the axle"):
        assert stated in text, stated
    assert f"{s.gyro.lsb_per_dps:g} LSB/(deg/s)" in proto and "131 LSB" not in proto
    # gyro: positive pitching forward, 65.5 LSB per deg/s
    assert sense_at(rate_dps=10.0).gyro == round(10.0 * s.gyro.lsb_per_dps)
    # acc_x: negative leaning forward; encoder: (x/r - pitch) cpr / 2 pi, floored
    assert sense_at(pitch_deg=5.0).acc_x < 0 < sense_at(pitch_deg=-5.0).acc_x
    r = Plant(run).params.mech.r
    assert sense_at(x=r).enc_l == math.floor(s.encoder.cpr / (2 * math.pi)) == 651
    assert sense_at(pitch_deg=5.0).enc_r == -57


def test_a_positive_duty_drives_forward_and_pitches_the_body_back():
    p = quiet_plant()
    duty = 0.10
    n = round(duty * DUTY_FULL_SCALE)
    m = p.params.motor
    stall = 2 * m.K * (duty * m.v_bat / m.R) ** 2  # both wheels, i = V/R, no back-EMF
    assert round(stall) == 61  # the doc's figure
    torques = []
    for _ in range(1 + p.params.delay):  # a duty acts 1 + d periods after it is sent
        p.advance(n, n)
        assert p.motor_torque() == 0.0
    for _ in range(5):
        p.advance(n, n)
        torques.append(p.motor_torque())
    x, pitch = p.y[0], p.y[1]
    assert x > 0 and pitch < 0  # the wheels forward, the body back
    assert all(0 < t <= stall for t in torques) and max(torques) > 0.7 * stall
