"""Every way of stopping leaves a complete run directory: SIGINT, SIGTERM and SIGHUP, once
or twice, for sim, run, compare, reproduce and bench; exit 130 for SIGINT, 128 + n else."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import waits
from fake_mcu import FakeMcu
from test_run_storage import complete
from waits import wait_for_line, wait_for_rows


def start(*args: str, cwd: Path, **popen) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hil_bench", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = waits.TIMEOUT) -> None:
    waits.wait_for(path.exists, str(path), timeout, proc)


def stop(proc: subprocess.Popen, *sigs: signal.Signals, gap: float = 0.1) -> tuple[str, float]:
    """Send ``sigs`` ``gap`` s apart; (stderr, seconds from the first signal to the exit)."""
    t0 = time.monotonic()
    for i, sig in enumerate(sigs):
        if i:
            time.sleep(gap)
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    return err, time.monotonic() - t0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_sim_stopped_by_a_signal_writes_its_summary(tmp_path, sig):
    out = tmp_path / "r"
    proc = start("sim", "--duration", "1e5", "--out", str(out), cwd=tmp_path)
    wait_for_rows(out, 101, proc)  # the loop runs
    err, _ = stop(proc, sig)
    assert proc.returncode == 128 + sig and "Traceback" not in err, err
    s = complete(out)
    assert s["stopped_by"] == sig.name and not s["completed"] and s["steps"] > 100


def test_sighup_on_a_hil_run_leaves_a_complete_directory(tmp_path):
    """The terminal or the ssh session closes under a run against the virtual MCU."""
    out = tmp_path / "r"
    proc = start("run", "--duration", "60", "--quiet", "--out", str(out), cwd=tmp_path)
    wait_for_rows(out, 51, proc)
    err, _ = stop(proc, signal.SIGHUP)
    assert proc.returncode == 129 and "Traceback" not in err, err
    s = complete(out)
    assert s["stopped_by"] == "SIGHUP" and 50 < s["steps"] < 6000
    assert s["mcu_status"] is not None  # STOP was sent and answered
    print(f"\nSIGHUP: exit 129 after {s['steps']} samples, summary and recording complete")


def test_a_second_ctrl_c_while_a_board_ignores_stop_still_writes_the_summary(tmp_path):
    out = tmp_path / "r"
    with FakeMcu(ignore_stop=True) as mcu:
        proc = start("run", "--port", mcu.device, "--duration", "60", "--quiet", "--out",
                     str(out), cwd=tmp_path)
        wait_for_rows(out, 1, proc)
        err, took = stop(proc, signal.SIGINT, signal.SIGINT, gap=0.2)
    assert proc.returncode == 130 and "Traceback" not in err, err
    s = complete(out)
    assert s["stopped_by"] == "SIGINT" and s["mcu_status"] is None
    # the second Ctrl-C cut the wait for STOP's answer short: without it, three tries
    assert mcu.stops < 3, mcu.stops
    print(f"\ndouble Ctrl-C, board ignoring STOP: exit 130 in {took:.2f} s, summary written")


def test_reproduce_and_compare_stop_with_what_they_have(tmp_path):
    out = tmp_path / "rep"
    proc = start("reproduce", "--no-figures", "--out", str(out), "--duration", "600",
                 cwd=tmp_path)
    wait_for_line(proc, "reproduce: case 2/")  # the first case is done
    err, _ = stop(proc, signal.SIGINT)
    assert proc.returncode == 130 and "Traceback" not in err, err
    res = json.loads((out / "results.json").read_text())
    assert res["stopped_by"] == "SIGINT" and 1 <= len(res["cases"]) < 8
    assert not (out / "results.md").exists()  # the table needs every case

    cmp = tmp_path / "cmp"
    proc = start("compare", "--duration", "60", "--out", str(cmp), cwd=tmp_path)
    wait_for(cmp / "lockstep" / "scenario.toml", proc, timeout=120)
    err, _ = stop(proc, signal.SIGTERM)
    assert proc.returncode == 143 and "Traceback" not in err, err
    result = json.loads((cmp / "compare.json").read_text())
    assert result["stopped_by"] == "SIGTERM" and "realtime" not in result["runs"]
    assert complete(cmp / "sil")["completed"] and not complete(cmp / "lockstep")["completed"]


def test_bench_stopped_writes_the_parts_it_finished(tmp_path):
    out = tmp_path / "b"
    tmp = tmp_path / "tmp"  # where the realtime part makes its run directory
    tmp.mkdir()
    proc = start("bench", "--only", "link,realtime", "--quick", "--out", str(out), cwd=tmp_path,
                 env={**os.environ, "TMPDIR": str(tmp)})
    wait_for_line(proc, "bench: realtime")  # link is done
    waits.wait_for(lambda: list(tmp.glob("hil-bench-rt-*/run/firmware.json")),
                   "the realtime part's run to start", proc=proc)
    err, _ = stop(proc, signal.SIGINT)
    assert proc.returncode == 130 and "Traceback" not in err, err
    res = json.loads((out / "bench.json").read_text())
    assert res["stopped_by"] == "SIGINT" and "link" in res and "realtime" not in res
