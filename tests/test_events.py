"""Scripted scenarios: [[events]] fire at their sample, [expect] gives PASS/FAIL/SKIP lines,
summary.json holds them and a failed expectation exits with code 3."""

import json
import math

import numpy as np
import pytest

import hil_bench
from hil_bench.config import ConfigError, apply_values, load_run
from hil_bench.plant.faults import KINDS, LINK_BIT
from hil_bench.scenario_io import write_resolved

SCRIPTED = """
duration_s = 3.0
seed = 3
delay = 2
[controller]
mode = "mpc+tdc"
[[events]]
t = 0.5
push = { force_n = 300.0, duration_s = 0.1 }
[[events]]
t = 1.234
fault = { kind = "gyro_bias", value_dps = 40.0, duration_s = 0.05 }
[expect]
fell = false
max_abs_pitch_deg = { lt = LIMIT }
recovered_within_s = { le = 2.0 }
deadline_misses = 0
"""


def scenario(tmp_path, text=SCRIPTED, limit=10.0, name="scripted.toml"):
    path = tmp_path / name
    path.write_text(text.replace("LIMIT", repr(limit)))
    return path


def test_events_fire_at_their_sample(tmp_path):
    res = hil_bench.run(str(scenario(tmp_path)), target="sil")
    a = res.arrays
    push = np.flatnonzero(a["push_force"])
    assert (push[0], push[-1]) == (50, 59)  # t = 0.5 s: sample 50, 0.1 s: 10 samples
    bias = np.flatnonzero(a["active_faults"] & 1 << KINDS["gyro_bias"].bit)
    assert (bias[0], bias[-1]) == (124, 128)  # t = 1.234 s: the sample after, 5 samples
    clean = hil_bench.run(str(scenario(tmp_path)), target="sil", events=[a_push()]).arrays
    assert np.array_equal(a["gyro"][:124], clean["gyro"][:124])
    assert a["gyro"][124] - clean["gyro"][124] == pytest.approx(40.0 * 65.5, abs=1)
    log = res.summary["events"]
    assert [(e["sample"], e["end_sample"], e["fired"]) for e in log] == [(50, 60, True),
                                                                        (124, 129, True)]


def a_push() -> dict:
    return {"t": 0.5, "push": {"force_n": 300.0, "duration_s": 0.1}}


def test_a_push_event_is_the_push_table_to_the_bit(tmp_path, root):
    text = (root / "config" / "scenarios" / "push.toml").read_text()
    no_table = tmp_path / "push.toml"
    no_table.write_text(text.replace("force_n = 300.0", "force_n = 0.0"))
    by_event = hil_bench.run(str(no_table), target="sil", duration=3.0,
                             events=[{"t": 1.0, "push": {"force_n": 300.0}}]).arrays
    by_table = hil_bench.run("push", target="sil", duration=3.0).arrays
    assert np.array_equal(by_event["pitch"], by_table["pitch"])
    assert np.count_nonzero(by_event["push_force"]) == 10


def test_expectations_pass_fail_and_skip_in_the_summary_and_the_exit_code(tmp_path, run_cli):
    ok = run_cli("sim", "--scenario", str(scenario(tmp_path)), "--json", str(tmp_path / "a.json"))
    assert ok.returncode == 0, ok.stderr
    assert "PASS fell = false (want == false)" in ok.stdout
    assert "SKIP deadline_misses: a SIL run has no deadlines" in ok.stdout
    bad = run_cli("sim", "--scenario", str(scenario(tmp_path, limit=0.5, name="b.toml")),
                  "--json", str(tmp_path / "b.json"))
    assert bad.returncode == 3, bad.stdout + bad.stderr
    fail = [line for line in bad.stdout.splitlines() if line.startswith("FAIL")]
    assert len(fail) == 1 and fail[0].startswith("FAIL max_abs_pitch_deg = ")
    assert fail[0].endswith("(want < 0.5)")
    s = json.loads((tmp_path / "b.json").read_text())
    results = {r["key"]: r["result"] for r in s["expectations"]}
    assert results == {"fell": "PASS", "max_abs_pitch_deg": "FAIL",
                       "recovered_within_s": "PASS", "deadline_misses": "SKIP"}
    assert s["expectations_failed"] == 1


def test_assert_ok_names_the_failed_expectation(tmp_path):
    res = hil_bench.run(str(scenario(tmp_path, limit=0.5)), target="sil")
    with pytest.raises(AssertionError, match=r"FAIL max_abs_pitch_deg = .* \(want < 0.5\)"):
        res.assert_ok()


def test_recovery_is_measured_from_the_end_of_the_last_event():
    res = hil_bench.run("paper-nodelay", target="sil", duration=6.0, controller="mpc+tdc",
                        events=[{"t": 1.0, "push": {"force_n": 600.0, "duration_s": 0.1}}])
    s, pitch = res.summary, np.degrees(res.arrays["pitch"])
    k = 110 + round(s["recovered_within_s"] * 100)  # the push ends at sample 110
    final = pitch[-100:].mean()
    assert s["recovered_within_s"] > 0.1
    assert np.all(np.abs(pitch[k:] - final) < 1.0) and abs(pitch[k - 1] - final) >= 1.0
    assert type(s["recovered_within_s"]) is float  # not np.float64: its repr leaks in asserts


def test_expectation_values_are_python_numbers_whatever_the_summary_holds():
    from hil_bench.expect import Condition, Expect, evaluate

    expect = Expect(max_abs_pitch_deg=Condition(lt=5.0), saturated_steps=Condition(le=0.0))
    res = evaluate(expect, {"max_abs_pitch_deg": np.float64(3.22), "saturated_steps": np.int64(2)})
    assert [(type(r["measured"]), r["measured"]) for r in res] == [(float, 3.22), (int, 2)]
    assert "np." not in repr(res)


def test_a_fall_fails_recovery_with_the_reason(tmp_path):
    res = hil_bench.run("paper-nodelay", target="sil", duration=4.0,
                        events=[{"t": 1.0, "fault": {"kind": "motor_dead"}}],
                        expect={"recovered_within_s": {"le": 1.0}, "fell": False})
    lines = [hil_bench.expect.line(r) for r in res.summary["expectations"]]
    assert res.summary["fell"]
    assert lines[0] == "FAIL fell = true (want == false)"
    assert lines[1].startswith("FAIL recovered_within_s = none (want <= 1): it fell at ")


def test_resolved_scenario_keeps_events_and_expectations(tmp_path):
    cfg = load_run(str(scenario(tmp_path)))
    (tmp_path / "out").mkdir()
    write_resolved(cfg, tmp_path / "out" / "scenario.toml")
    again = load_run(str(tmp_path / "out" / "scenario.toml"))
    assert again.scenario.events == cfg.scenario.events
    assert again.scenario.expect == cfg.scenario.expect


def test_a_sweep_sets_an_events_value_by_index(tmp_path):
    cfg = apply_values(load_run(str(scenario(tmp_path))), {"events.1.fault.value_dps": 7.0},
                       "sweep.toml")
    assert cfg.scenario.events[1].fault.value_dps == 7.0
    with pytest.raises(ConfigError, match="loss is not a parameter of gyro_bias"):
        apply_values(cfg, {"events.1.fault.loss": 0.5}, "sweep.toml")
    with pytest.raises(ConfigError, match="unknown key 'events.5.fault.loss'"):
        apply_values(cfg, {"events.5.fault.loss": 0.5}, "sweep.toml")


@pytest.mark.parametrize(("body", "message"), [
    ('[[events]]\nt = 1.0\nfault = { kind = "gyro_bais", value_dps = 1.0 }',
     "key 'events[0].fault.kind' = 'gyro_bais' is not one of gyro_stuck"),
    ('[[events]]\nt = 1.0\nfault = { kind = "gyro_bias" }', "gyro_bias needs value_dps"),
    ('[[events]]\nt = 1.0\nfault = { kind = "gyro_stuck", side = "left" }',
     "gyro_stuck has no side"),
    ('[[events]]\nt = 1.0\nfault = { kind = "motor_weak", factor = -1.0 }',
     "key 'events[0].fault.factor' = -1.0 is out of range"),
    ('[[events]]\nt = 1.0', "an event has one of push, fault, link (got none)"),
    ('[[events]]\nt = 1.0\npush = { force_n = 1.0 }\nlink = { faults = "drop=1" }',
     "got push, link"),
    ('[[events]]\nt = 2.0\npush = { force_n = 1.0 }\n[[events]]\nt = 1.0\npush = { force_n = 1.0 }',
     "events[1].t = 1 is before events[0].t = 2"),
    ('[[events]]\nt = 1.0\nlink = { faults = "drop=2" }',
     "drop='2': drop = 2.0 is out of range: must be a probability"),
    ('[expect]\nmax_abs_pitch_deg = { below = 3 }', "unknown key 'expect.max_abs_pitch_deg.below'"),
    ('[expect]\npitch = { lt = 3 }', "unknown key 'expect.pitch'"),
    ('[expect]\nmax_abs_pitch_deg = {}', "give at least one of lt, le, gt, ge, eq"),
    ('[expect]\nfailsafe_within_ms = { le = 60 }', "failsafe_within_ms needs a link event"),
    ('events = 3', "'events' must be an array of tables"),
])
def test_bad_events_and_expectations_are_one_line_errors(tmp_path, run_cli, body, message):
    path = tmp_path / "bad.toml"
    path.write_text(f"duration_s = 1.0\n{body}\n")
    r = run_cli("sim", "--scenario", str(path))
    assert r.returncode == 2, r.stdout + r.stderr
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_overlapping_pushes_are_refused_before_any_work(tmp_path, run_cli):
    path = tmp_path / "two.toml"
    path.write_text('duration_s = 2.0\n[push]\nforce_n = 100.0\ntime_s = 1.0\n'
                    '[[events]]\nt = 1.05\npush = { force_n = 50.0 }\n')
    out = tmp_path / "run"
    r = run_cli("sim", "--scenario", str(path), "--out", str(out))
    assert r.returncode == 2 and "overlaps the push of [push]" in r.stderr, r.stderr
    assert not out.exists()


LINK = """
duration_s = 2.5
seed = 1
delay = 2
[[events]]
t = 1.0
link = { faults = "drop=1.0", duration_s = 0.2 }
[expect]
fell = false
failsafe_within_ms = { le = 60 }
recovered_within_s = { le = 1.5 }
"""


def test_link_events_are_skipped_in_sil_and_refused_in_lockstep(tmp_path, run_cli):
    path = scenario(tmp_path, LINK, name="link.toml")
    res = hil_bench.run(str(path), target="sil")
    assert res.summary["events"][0]["skipped"] == "a SIL run has no link"
    skip = [r for r in res.summary["expectations"] if r["key"] == "failsafe_within_ms"]
    assert skip[0]["result"] == "SKIP"
    r = run_cli("run", "--scenario", str(path), "--mode", "lockstep")
    assert r.returncode == 2 and "needs real time (--mode realtime)" in r.stderr, r.stderr


def test_a_link_loss_in_real_time_engages_the_mcus_failsafe_in_time(tmp_path):
    path = scenario(tmp_path, LINK, name="link.toml")
    res = hil_bench.run(str(path), target="vmcu", pacing="realtime", out=tmp_path / "run",
                        rerun=False)
    s, a = res.summary, res.arrays
    lost = np.flatnonzero(a["active_faults"] & 1 << LINK_BIT)
    assert (lost[0], lost[-1]) == (100, 119)
    assert s["link_event_misses"] == 20  # every SENSOR of the 200 ms was lost
    assert np.all(a["missed"][100:120] == 1)
    # The firmware's failsafe: 50 ms after the last SENSOR it got (sample 99's, ~10 ms before).
    assert 35.0 <= s["failsafe_within_ms"] <= 60.0, s["events"]
    assert np.all(a["duty_act_l"][108 + 3:120] == 0)  # its motors off, as its pins say
    assert not s["fell"] and math.isfinite(s["recovered_within_s"])
    results = {r["key"]: r["result"] for r in s["expectations"]}
    assert results == {"fell": "PASS", "failsafe_within_ms": "PASS",
                       "recovered_within_s": "PASS"}, s["expectations"]
