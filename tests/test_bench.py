"""hil-bench run: the plant against the real firmware in the virtual MCU, end to end."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest
from waits import wait_for_rows

from hil_bench.link.protocol import Flag
from hil_bench.records import load_arrays
from hil_bench.runner.stages import STAGES
from hil_bench.viz.rerun_log import count_rows
from hil_bench.vmcu import VirtualMCU

PLANT_COLUMNS = ["t", "x", "pitch", "speed", "pitch_rate", "i_l", "i_r", "gyro", "acc_x",
                 "acc_z", "enc_l", "enc_r", "duty_l", "duty_r", "duty_act_l", "est_pitch",
                 "h_hat", "tau_cmd"]  # not fw_cycles: interrupts landing inside the step vary


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory, run_cli):
    """Two lockstep runs of the same scenario and seed."""
    out = []
    for i in range(2):
        d = tmp_path_factory.mktemp(f"lockstep{i}")
        res = run_cli("run", "--mode", "lockstep", "--duration", "5", "--seed", "7", "--quiet",
                      "--out", str(d / "run"), "--json", str(d / "s.json"), timeout=300)
        assert res.returncode == 0, res.stderr
        out.append((d / "run", json.loads((d / "s.json").read_text()), res.stdout))
    return out


def test_lockstep_run_stays_up_and_writes_a_complete_run_directory(lockstep_runs):
    run_dir, s, stdout = lockstep_runs[0]
    assert s["target"] == "vmcu" and s["pacing"] == "lockstep" and not s["fell"]
    assert s["steps"] == 500 and s["completed"] and s["deadline_misses"] == 0
    for key in ("rtt_ms", "lateness_us", "fw_cycles", "rtt_limit_ms", "crc_errors",
                "dropped_frames", "baud", "rate_hz", "recording"):
        assert key in s
    assert s["crc_errors"] == 0 and s["dropped_frames"] == 0
    assert 1000 < s["fw_cycles"]["p50"] < 160_000
    for name in ("arrays.npy", "summary.json", "scenario.toml", "firmware.json",
                 "recording.rrd", "vehicle.toml", "controller.toml"):
        assert (run_dir / name).exists(), name
    assert json.loads((run_dir / "firmware.json").read_text())["build_id"].startswith("0x")
    assert len(load_arrays(run_dir)) == 500
    assert "hil-bench replay" in stdout
    assert "at 500000 baud" in s["vmcu"]  # the firmware's USART, as simavr saw it


def test_vmcu_firmware_is_built_for_the_runs_baud(tmp_path, run_cli):
    """--baud with the virtual MCU is the firmware's USART speed (simavr paces the UART by
    UBRR, not the pty), and the wire-time floor is computed for it."""
    from hil_bench.runner.summary import rtt_limit_ms

    res = run_cli("run", "--mode", "lockstep", "--baud", "1000000", "--duration", "1",
                  "--quiet", "--out", str(tmp_path / "run"), "--json", str(tmp_path / "s.json"))
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["baud"] == 1_000_000 and "at 1000000 baud" in s["vmcu"]
    assert s["rtt_limit_ms"] == pytest.approx(rtt_limit_ms(1_000_000, s["fw_cycles"]["p50"],
                                                           16_000_000))
    assert "avr-" in s["firmware"]["elf"] and s["firmware"]["elf"].count("-1000000/") == 1


def test_rerun_recording_holds_every_pitch_sample(lockstep_runs):
    run_dir, s, _ = lockstep_runs[0]
    rows = count_rows(run_dir / "recording.rrd")
    # one row a sample, plus the static series style logged once
    assert rows["/pitch/plant"] == s["steps"] + 1
    assert rows["/pitch/firmware"] == s["steps"] + 1
    assert rows["/cycles/control_step"] == s["steps"] + 1


def test_two_lockstep_runs_with_the_same_seed_are_identical(lockstep_runs):
    a, b = (load_arrays(r[0]) for r in lockstep_runs)
    for col in PLANT_COLUMNS:
        assert np.array_equal(a[col], b[col], equal_nan=True), col


def test_lockstep_hil_agrees_with_sil(lockstep_runs, tmp_path, run_cli):
    """The paper's Fig. 15 check: HIL lockstep against SIL, same scenario and seed, closed
    loop. The firmware computes the same bits as the host build (docs/firmware.md), so the
    trajectories are the same, not merely close."""
    res = run_cli("sim", "--duration", "5", "--seed", "7", "--out", str(tmp_path / "sil"))
    assert res.returncode == 0, res.stderr
    sil, hil = load_arrays(tmp_path / "sil"), load_arrays(lockstep_runs[0][0])
    d = np.abs(sil["pitch"] - hil["pitch"]).max()
    print(f"\nmax |pitch SIL - pitch HIL lockstep| over 5 s: {d:.3g} rad")
    assert d < 1e-9
    assert np.array_equal(sil["duty_l"], hil["duty_l"])


def test_realtime_run_completes_and_reports_its_timing(tmp_path, run_cli):
    res = run_cli("run", "--duration", "3", "--quiet", "--out", str(tmp_path / "run"),
                  "--json", str(tmp_path / "s.json"), timeout=120)
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["pacing"] == "realtime" and s["steps"] == 300 and s["completed"]
    assert s["rtt_ms"]["p50"] is not None and s["rtt_ms"]["p50"] > 0.5 * s["rtt_limit_ms"]
    assert s["lateness_us"]["p50"] is not None
    print(f"\nreal time, 3 s: {s['deadline_misses']} misses, RTT p50 {s['rtt_ms']['p50']:.2f} "
          f"ms p99 {s['rtt_ms']['p99']:.2f} ms (floor {s['rtt_limit_ms']:.2f} ms), lateness p99 "
          f"{s['lateness_us']['p99']:.0f} us")


def test_sigint_leaves_a_valid_run_directory(tmp_path, root):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil_bench", "run", "--duration", "60", "--quiet",
         "--out", str(out)], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_rows(out, 51, proc)  # past the handshake, the loop runs
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["stopped_by"] == "SIGINT" and not s["completed"]
    arr = load_arrays(out)
    assert 50 < len(arr) == s["steps"] < 6000
    rows = count_rows(out / "recording.rrd")  # closed cleanly: rerun reads it all back
    assert rows["/pitch/plant"] == len(arr) + 1
    status = s["mcu_status"]
    assert status is not None and status["flags"] & Flag.FAILSAFE, s  # STOP answered: duty 0


def test_missing_port_is_a_one_line_error(run_cli):
    res = run_cli("run", "--port", "/dev/does-not-exist", "--duration", "1")
    assert res.returncode == 2
    assert res.stderr.strip() == "hil-bench: error: serial port /dev/does-not-exist does not exist"


def test_handshake_mismatch_is_a_one_line_error(tmp_path, root, run_cli):
    """A board flashed for another scenario: the parameter hash differs."""
    build = subprocess.run(["make", "-s", "-C", str(root / "firmware"), "avr",
                            "SCENARIO=paper-nodelay", f"AVR_BUILD={tmp_path}"],
                           capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    with VirtualMCU(tmp_path / "hil_fw.elf", pacing="lockstep") as mcu:
        res = run_cli("run", "--port", mcu.port, "--scenario", "paper-delay2", "--mode",
                      "lockstep", "--duration", "1", "--out", str(tmp_path / "run"))
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "parameter hash" in lines[0] and "differs" in lines[0]
    assert not (tmp_path / "run" / "arrays.npy").exists()  # nothing that looks like a run


def test_compare_reports_every_pair(tmp_path, run_cli):
    js = tmp_path / "c.json"
    res = run_cli("compare", "--duration", "2", "--out", str(tmp_path / "cmp"), "--json",
                  str(js), timeout=300)
    assert res.returncode == 0, res.stderr
    c = json.loads(js.read_text())
    pairs = {(p["a"], p["b"]): p for p in c["pairs"]}
    assert set(pairs) == {("sil", "hil-lockstep"), ("sil", "hil-realtime"),
                          ("hil-lockstep", "hil-realtime")}
    for p in pairs.values():
        assert {"max_abs_pitch_diff_rad", "max_abs_duty_diff", "max_abs_torque_diff_nm"} <= set(p)
    assert pairs[("sil", "hil-lockstep")]["max_abs_pitch_diff_rad"] == 0.0
    assert c["runs"]["hil-lockstep"]["deadline_misses"] == 0
    assert "deadline_misses" in c["runs"]["hil-realtime"]


def test_dashboard_renders_a_run_offscreen(lockstep_runs, tmp_path, run_cli):
    png = tmp_path / "dash.png"
    res = run_cli("dashboard", str(lockstep_runs[0][0]), "--png", str(png),
                  env={"QT_QPA_PLATFORM": "offscreen"})
    assert res.returncode == 0, res.stderr
    assert "500 samples" in res.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


@pytest.mark.parametrize("args, expect", [
    (["--faults", "drop=2"],
     "faults: drop='2': drop = 2.0 is out of range: must be a probability in [0, 1]"),
    (["--faults", "nope=1"], "faults: unknown"),
    (["--baud", "0"], "--baud 0: must be a positive number"),
    (["--rate", "100"], "unrecognized arguments: --rate"),  # the rate is config/'s
    (["--baud", "3000000"], "--baud 3000000: the atmega328p's USART at 16 MHz cannot make it"),
    (["--baud", "230400"], "--baud 230400: the atmega328p's USART at 16 MHz cannot make it (3.5"),
])
def test_bad_run_options_are_one_line_errors(args, expect, tmp_path, run_cli):
    res = run_cli("run", *args, "--duration", "1", "--out", str(tmp_path / "run"))
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], lines
    assert not (tmp_path / "run").exists()  # nothing that looks like a run


# --- hil-bench bench's rate sweep -------------------------------------------------------


def fake_run(steps_ms: float, misses_at: float = 1e9, wire_ms: float = 0.55):
    """A stand-in for benchmarks._realtime_run: a firmware whose step takes ``steps_ms``
    behind a link of ``wire_ms`` a round, missing deadlines from ``misses_at`` Hz on;
    records the rates it was run at."""
    ran: list[float] = []

    def run(cfg, baud, rerun=False, elf=None):
        rate = cfg.vehicle.sampling.rate_hz
        ran.append(rate)
        cycles = steps_ms * 16_000
        return {"deadline_misses": 3 if rate >= misses_at else 0, "steps": 10,
                "completed": True, "fell": False, "rtt_ms": {"p50": 1.0, "p99": 1.5},
                "rtt_limit_ms": wire_ms + steps_ms, "lateness_us": {"p50": 1.0, "p99": 9.0},
                "fw_cycles": {"p50": cycles, "max": cycles}, "firmware": {"f_cpu": 16_000_000}}

    return run, ran


def test_rate_sweep_skips_rates_the_step_cannot_fit_and_stops_at_a_miss(monkeypatch):
    from hil_bench import benchmarks as b
    from hil_bench.config import load_run

    run, ran = fake_run(3.5)  # today's paper controller: 3.5 ms
    monkeypatch.setattr(b, "_realtime_run", run)
    r = b.rate_sweep(load_run("paper-delay2"), 1.0)
    assert ran == [100.0, 200.0]  # 500 and 1000 cannot answer in time; 2000 not tried
    assert "no reply can be in time" in r["by_rate"]["500"]["skipped"]
    assert "control step 3.50 ms" in r["by_rate"]["1000"]["skipped"]
    assert r["ceiling_hz"] == 200.0 and "2000" not in r["by_rate"]

    run, ran = fake_run(0.01)  # a free step: 2000 Hz is tried, but 1 Mbaud's 0.55 ms
    monkeypatch.setattr(b, "_realtime_run", run)  # of wire time is longer than its period
    r = b.rate_sweep(load_run("paper-delay2"), 1.0)
    assert r["ceiling_hz"] == 1000.0 and "skipped" in r["by_rate"]["2000"]
    run, ran = fake_run(0.01, wire_ms=0.3)  # a faster link: 2000 Hz runs
    monkeypatch.setattr(b, "_realtime_run", run)
    assert b.rate_sweep(load_run("paper-delay2"), 1.0)["ceiling_hz"] == 2000.0
    assert ran == [100.0, 200.0, 500.0, 1000.0, 2000.0]

    run, ran = fake_run(0.01, misses_at=1000.0)
    monkeypatch.setattr(b, "_realtime_run", run)
    assert b.rate_sweep(load_run("paper-delay2"), 1.0)["ceiling_hz"] == 500.0
    assert ran[-1] == 1000.0  # it missed: no faster rate


def test_at_rate_scales_the_plant_step():
    from hil_bench.benchmarks import at_rate
    from hil_bench.config import load_run

    base = load_run("paper-delay2")  # 100 Hz x 4 substeps: 2.5 ms
    got = {r: at_rate(base, r).vehicle.sampling.substeps for r in (100.0, 200.0, 500.0, 2000.0)}
    assert got == {100.0: 4, 200.0: 2, 500.0: 1, 2000.0: 1}


def test_bench_rates_runs_every_firmware_and_a_fall_does_not_end_a_run(tmp_path, run_cli):
    """The bench entry with tiny runs (no timing asserted: speed targets are the
    benchmarks'): each firmware at its baud at 100 and 200 Hz against the virtual MCU (the
    fast scenarios at their own rate), the bench's stages timed; controller none falls at
    about 1.3 s and its run still goes on to the end."""
    res = run_cli("bench", "--only", "rates", "--quick", "--rate-seconds", "1.6", "--out",
                  str(tmp_path), timeout=600)
    assert res.returncode == 0, res.stderr
    data = json.loads((tmp_path / "bench.json").read_text())["rates"]
    assert {k: fw["baud"] for k, fw in data["firmwares"].items()} == {
        "mpc+tdc": 1_000_000, "fast-500": 1_000_000, "fast-1000": 2_000_000,
        "none": 1_000_000, "none-2M": 2_000_000, "pd": 1_000_000}
    own = {"fast-500": (("500", 800),), "fast-1000": (("1000", 1600),)}
    for mode, fw in data["firmwares"].items():
        wire_ms = 0.55 * 1_000_000 / fw["baud"]
        rates = own.get(mode, (("100", 160), ("200", 320)))
        assert list(fw["by_rate"]) == [r for r, _ in rates], (mode, fw["by_rate"])
        for rate, steps in rates:
            v = fw["by_rate"][rate]
            assert v["completed"] and v["steps"] == steps, (mode, rate, v)
            assert isinstance(v["deadline_misses"], int)
            # today's fast steps do not fit their period: they may answer nothing in time,
            # and then there is no step measured to add to the floor
            if mode not in own or v["deadline_misses"] < v["steps"]:
                assert v["rtt_limit_ms"] > wire_ms and v["fw_cycles"]["p50"] > 0
            assert set(v["host_stages_us"]) == set(STAGES), v["host_stages_us"]
    assert data["firmwares"]["none"]["by_rate"]["100"]["fell"]
    assert not data["firmwares"]["mpc+tdc"]["by_rate"]["100"]["fell"]
    table = (tmp_path / "bench.md").read_text()
    assert "Rate sweep: real time against the virtual MCU, 1.6 s a rate" in table
    assert "| controller none (paper-delay2, --controller none) | 1,000,000 | 200 |" in table
    assert "| controller none at 2 Mbaud | 2,000,000 | 200 |" in table
    assert "| the paper's controller (fast-500) | 1,000,000 | 500 |" in table
    assert "| the paper's controller (fast-1000) | 2,000,000 | 1000 |" in table
    assert "The bench's time per step by stage" in table
    bad = run_cli("bench", "--only", "rates", "--rate-seconds", "0", "--out",
                  str(tmp_path / "x"))
    assert bad.returncode == 2 and "--rate-seconds 0" in bad.stderr
