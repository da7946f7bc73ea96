"""The Python API: hil_bench.run, the function every run command wraps."""

import json

import numpy as np
import pytest

import hil_bench
from hil_bench.records import COLUMNS, load_arrays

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
