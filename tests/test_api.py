"""The Python API: hil_bench.run, the function every run command wraps."""

import inspect
import json

import numpy as np
import pytest
import serial

import hil_bench
from hil_bench.config import load_run
from hil_bench.link import Link
from hil_bench.params import params_for_run
from hil_bench.records import COLUMNS, load_arrays
from hil_bench.runner.endpoints import CoreEndpoint, Endpoint, SerialEndpoint

TRAJECTORY = ["pitch", "speed", "x", "duty_l", "duty_r", "duty_act_l", "tau_cmd", "est_pitch",
              "h_hat", "gyro", "acc_x", "enc_l"]


def test_a_sil_run_without_out_writes_nothing_and_returns_its_rows(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = hil_bench.run("paper-delay2", target="sil", duration=2.0, seed=1)
    assert res.dir is None and list(tmp_path.iterdir()) == []
    assert res.arrays.dtype.names == tuple(n for n, _, _ in COLUMNS)
    assert len(res.arrays) == res.summary["steps"] == 200
    assert res.summary["target"] == "sil" and res.summary["completed"] is True
    assert res.summary["seed"] == 1 and not res.summary["fell"]


def test_out_writes_the_run_directory_the_cli_writes(tmp_path):
    res = hil_bench.run("push", duration=1.0, out=tmp_path / "r", rerun=False)
    assert res.dir == tmp_path / "r"
    assert json.loads((res.dir / "summary.json").read_text()) == json.loads(
        json.dumps(res.summary))
    assert load_arrays(res.dir).tobytes() == res.arrays.tobytes()
    assert {p.name for p in res.dir.iterdir()} == {
        "arrays.npy", "summary.json", "firmware.json", "scenario.toml", "vehicle.toml",
        "controller.toml"}


@pytest.mark.parametrize("kwargs, expect", [
    ({"target": "sil", "faults": "drop=0.1"}, "--faults: link faults need a link"),
    ({"target": "vmcu", "faults": "drop=2"}, "faults: drop"),
    ({"target": "/dev/no-such-port"}, "serial port /dev/no-such-port does not exist"),
    ({"pacing": "fast"}, "--mode 'fast': the pacing must be one of"),
    ({"baud": 0}, "--baud 0"),
    ({"delay": 99}, "--delay"),
    ({"controller": "pid"}, "--controller"),
])
def test_a_bad_value_raises_the_cli_s_user_error_before_any_work(tmp_path, kwargs, expect):
    with pytest.raises(hil_bench.UserError) as e:
        hil_bench.run("push", out=tmp_path / "r", **kwargs)
    assert expect in str(e.value) and e.value.code == 2
    assert not (tmp_path / "r").exists()


def test_sil_and_hil_lockstep_over_a_lossy_link_give_the_same_bits():
    """One loop for both: the firmware in the virtual MCU, 1 % of the frames dropped each
    way (lockstep sends a lost SENSOR again), equals the host build of the core."""
    sil = hil_bench.run("push", target="sil", duration=2.0)
    hil = hil_bench.run("push", target="vmcu", pacing="lockstep", duration=2.0,
                        faults="drop=0.01,seed=4")
    s = hil.summary
    print(f"\nresent {s['resent_frames']}, dropped {s['faults']}, cycles {s['fw_cycles']}")
    assert s["resent_frames"] > 0 and s["deadline_misses"] == 0
    for col in TRAJECTORY:
        assert np.array_equal(sil.arrays[col], hil.arrays[col]), col


def test_both_endpoints_implement_every_member_of_the_endpoint_protocol():
    """The loop, the events' schedule and the API call an endpoint only through Endpoint
    (finish, firmware_info and the link events included): both kinds have each member,
    each method with the protocol's parameters."""
    core = CoreEndpoint(params_for_run(load_run("push")))
    port = serial.serial_for_url("loop://", timeout=0)
    try:
        mcu = SerialEndpoint(Link(port), "loop://", "serial", 0.01)
        methods = [n for n, v in vars(Endpoint).items() if callable(v) and n[0] != "_"]
        assert {"finish", "firmware_info", "start_link_event", "end_link_event",
                "check_alive"} <= set(methods)
        for ep in (core, mcu):
            assert isinstance(ep, Endpoint), type(ep)
            for name in methods:
                want = list(inspect.signature(getattr(Endpoint, name)).parameters)
                got = list(inspect.signature(getattr(type(ep), name)).parameters)
                assert got == want, (type(ep).__name__, name)
    finally:
        port.close()
