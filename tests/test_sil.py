"""Closed-loop software-in-the-loop runs and the sim / reproduce commands."""

import json

import numpy as np
import pytest

from hil_bench.api import run_config
from hil_bench.config import list_scenarios, load_run
from hil_bench.params import params_for_run
from hil_bench.records import load_arrays

SUMMARY_KEYS = {
    "scenario",
    "controller",
    "target",
    "delay_samples",
    "steps",
    "duration_s",
    "fell",
    "max_abs_pitch_deg",
    "rms_pitch_deg",
    "max_abs_torque_nm",
    "max_abs_duty",
}


@pytest.mark.parametrize("name", list_scenarios())
def test_every_scenario_stays_up_with_mpc_tdc_and_falls_without_control(name):
    up = run_config(load_run(name, controller="mpc+tdc")).summary
    assert not up["fell"], up
    assert up["max_abs_pitch_deg"] < 10.0
    down = run_config(load_run(name, controller="none")).summary
    assert down["fell"], down
    assert down["max_abs_torque_nm"] == 0.0


def test_same_seed_gives_identical_arrays_and_another_seed_does_not():
    a = run_config(load_run("paper-delay2", duration_s=2.0, seed=5)).arrays
    b = run_config(load_run("paper-delay2", duration_s=2.0, seed=5)).arrays
    c = run_config(load_run("paper-delay2", duration_s=2.0, seed=6)).arrays
    assert a.tobytes() == b.tobytes()  # bit for bit, NaN columns included
    assert not np.array_equal(a["gyro"], c["gyro"])


def test_sim_command_writes_summary_and_arrays(tmp_path, run_cli):
    out, js = tmp_path / "run", tmp_path / "s.json"
    res = run_cli(
        "sim", "--scenario", "push", "--duration", "3", "--out", str(out), "--json", str(js)
    )
    assert res.returncode == 0, res.stderr
    assert "push" in res.stdout and "stayed up" in res.stdout
    summary = json.loads(js.read_text())
    assert summary.keys() >= SUMMARY_KEYS
    assert summary["target"] == "sil" and summary["steps"] == 300 and summary["fell"] is False
    arr = load_arrays(out)
    assert len(arr) == 300
    assert np.allclose(np.diff(arr["t"]), 0.01)
    assert np.degrees(np.abs(arr["pitch"]).max()) == pytest.approx(summary["max_abs_pitch_deg"])
    # the same run directory as a HIL run's: a rerun recording read back, the core's build
    from hil_bench.viz.rerun_log import count_rows

    assert count_rows(out / "recording.rrd")["/pitch/plant"] == 300 + 1  # + the static style
    fw = json.loads((out / "firmware.json").read_text())
    assert fw["target"] == "host" and fw["build_id"].startswith("0x")
    # the run directory re-runs: the resolved scenario finds its vehicle and controller files
    again = run_cli("sim", "--scenario", str(out / "scenario.toml"), "--json", str(js))
    assert again.returncode == 0, again.stderr
    assert json.loads(js.read_text())["max_abs_pitch_deg"] == summary["max_abs_pitch_deg"]


def test_cli_overrides_reach_the_run(tmp_path, run_cli):
    js = tmp_path / "s.json"
    res = run_cli(
        "sim",
        "--scenario",
        "paper-delay2",
        "--controller",
        "none",
        "--delay",
        "1",
        "--duration",
        "0.5",
        "--json",
        str(js),
    )
    assert res.returncode == 0, res.stderr
    s = json.loads(js.read_text())
    assert (s["controller"], s["delay_samples"], s["steps"]) == ("none", 1, 50)


def test_reproduce_writes_table_and_figures(tmp_path, run_cli):
    res = run_cli(
        "reproduce", "--duration", "2", "--out", str(tmp_path), env={"QT_QPA_PLATFORM": "offscreen"}
    )
    assert res.returncode == 0, res.stderr
    table = (tmp_path / "results.md").read_text()
    assert "Fig. 13-14: MPC+TDC, d = 2" in table and "-44 %" in table
    assert "horizon MPC+TDC vs MPC+TDC, d = 2" in table
    pngs = sorted(tmp_path.glob("*.png"))
    assert len(pngs) == 9
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    results = json.loads((tmp_path / "results.json").read_text())
    cases = {c["case"]: c for c in results["cases"]}
    assert cases["fig9"]["fell"] and not cases["fig13"]["fell"]


def test_bench_command_writes_json_and_table(tmp_path, run_cli):
    res = run_cli("bench", "--only", "sil,link", "--quick", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    data = json.loads((tmp_path / "bench.json").read_text())
    assert data["sil"]["sil_steps_per_s"] > 0 and data["link"]["sensor_encode_per_s"] > 0
    table = (tmp_path / "bench.md").read_text()
    assert "| SIL steps/s (plant + C core + recording) |" in table and ">= 10,000" in table
    assert data["machine"]["date"] in table
    bad = run_cli("bench", "--only", "nope")
    assert bad.returncode == 2 and "unknown part 'nope'" in bad.stderr


def test_a_stalled_sil_period_holds_the_last_command():
    """A SIL run paced to the clock whose bench stalls for a whole period (the loop skips
    the sample): the core is not stepped, the last duty stays, no diagnostics."""
    import math

    from hil_bench.plant import Plant
    from hil_bench.runner.endpoints import CoreEndpoint

    run = load_run("paper-delay2")
    ep, plant = CoreEndpoint(params_for_run(run)), Plant(run)
    ep.submit(0, plant.sense())
    answered = ep.collect(0, None)
    held = ep.skip(1, 0.0)
    assert (held["duty_l"], held["duty_r"]) == (answered["duty_l"], answered["duty_r"])
    assert answered["duty_l"] != 0 and math.isnan(held["est_pitch"]) and held["flags"] == 0
