"""hil-bench sweep on a real Dask cluster: results equal the single runs, resume, a killed
sweep completes every point once, failures are rows, an existing scheduler, bad specs."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from waits import wait_for

from hil_bench.api import run_config
from hil_bench.sweep.spec import load_spec, points

SPEC = """[sweep]
scenario = "paper-delay2"
target = "sil"
duration_s = {duration}
seeds = 2

[grid]
controller = ["mpc", "mpc+tdc"]
delay = [0, 2]
"mismatch.mass" = [1.0, 1.2]
"""


def write_spec(tmp_path: Path, duration: float = 2.0, name: str = "small") -> Path:
    spec = tmp_path / f"{name}.toml"
    spec.write_text(SPEC.format(duration=duration))
    return spec


def sweep(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil_bench", "sweep", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def test_a_sweep_on_two_workers_equals_the_single_runs_and_resumes(tmp_path):
    spec = write_spec(tmp_path)
    res = sweep(str(spec), "--workers", "2", "--out", str(tmp_path / "out"), "--json",
                str(tmp_path / "s.json"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert (s["points"], s["computed"], s["skipped"], s["failed"]) == (16, 16, 0, 0)
    assert s["engine"] == "dask" and s["workers"] == 2
    assert s["scheduler"].startswith("tcp://127.0.0.1:")
    table = pq.read_table(tmp_path / "out" / "results.parquet").to_pylist()
    assert len({r["point_id"] for r in table}) == 16
    by_id = {r["point_id"]: r for r in table}
    for p in points(load_spec(spec)):  # each row is the single run of its point, to the bit
        single = run_config(p.cfg).summary
        r = by_id[p.point_id]
        assert r["error"] == "" and r["seed"] == p.seed
        assert r["controller"] == p.values["controller"]
        for key in ("max_abs_pitch_deg", "rms_pitch_deg", "max_abs_torque_nm", "fell",
                    "max_abs_est_error_deg", "steps", "saturated_steps"):
            assert r[key] == single[key], key
    again = sweep(str(spec), "--workers", "2", "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert "0 computed (0 failed), 16 already done" in again.stdout
    assert pq.read_table(tmp_path / "out" / "results.parquet").num_rows == 16


def test_a_killed_sweep_resumes_and_completes_every_point_once(tmp_path):
    spec = write_spec(tmp_path, duration=200.0, name="long")  # ~0.5 s a point
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "hil_bench", "sweep", str(spec),
                             "--workers", "2", "--out", str(out)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    results = out / "results.parquet"
    wait_for(lambda: results.exists() and pq.read_table(results).num_rows,
             f"a first row in {results}", proc=proc)
    import os

    os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its workers, no clean-up at all
    proc.communicate(timeout=30)
    partial = pq.read_table(results).num_rows  # readable after the kill
    assert 0 < partial < 16
    res = sweep(str(spec), "--workers", "2", "--out", str(out), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    ids = pq.read_table(results).column("point_id").to_pylist()
    assert len(ids) == 16 == len(set(ids))
    print(f"\nkilled with {partial} of 16 points written; the resume computed the other "
          f"{16 - partial}")


def test_a_failing_point_is_a_row_with_its_error_and_the_sweep_goes_on(tmp_path):
    """A real failure of one point's run: its --record directory cannot be created (a file
    is in the way); the other points run and are recorded."""
    spec = write_spec(tmp_path)
    out = tmp_path / "out"
    victim = points(load_spec(spec))[5]
    (out / "points").mkdir(parents=True)
    (out / "points" / victim.point_id).write_text("in the way\n")
    res = sweep(str(spec), "--workers", "2", "--out", str(out), "--record", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert f"point {victim.point_id}" in res.stderr and "failed" in res.stderr
    rows = {r["point_id"]: r for r in pq.read_table(out / "results.parquet").to_pylist()}
    assert len(rows) == 16
    assert "exists and is not a directory" in rows[victim.point_id]["error"]
    assert sum(1 for r in rows.values() if r["error"]) == 1
    assert len(list((out / "points").iterdir())) == 16  # 15 run directories and the file


def test_an_existing_scheduler_runs_the_sweep_and_the_json_names_it(tmp_path):
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                               "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        wait_for(sched_file.exists, f"the scheduler's {sched_file}", proc=procs[0])
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker",
                                       address, "--nworkers", "1", "--nthreads", "1",
                                       "--no-dashboard"], cwd=tmp_path,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        spec = write_spec(tmp_path)
        res = sweep(str(spec), "--scheduler", address, "--out", str(tmp_path / "out"),
                    "--json", str(tmp_path / "s.json"), cwd=tmp_path)
        assert res.returncode == 0, res.stderr
        s = json.loads((tmp_path / "s.json").read_text())
        assert s["scheduler"] == address and s["computed"] == 16 and s["workers"] == 1
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.mark.parametrize("text, expect", [
    ("[sweep]\nscenaro = 'x'\n[grid]\ndelay = [0]\n", "unknown key 'sweep.scenaro'"),
    ("[sweep]\n[grid]\n", "the grid is empty"),
    ("[grid]\n'mismatch.mass' = [1.0, 20.0]\n", "key 'mismatch.mass' = 20.0 is out of range"),
    ("[grid]\n'mpc.kp' = [1.0]\n", "unknown key 'mpc.kp'"),
    ("[grid]\ndelay = 2\n", "key 'grid.delay' must be a non-empty list"),
    ("[sweep]\nseeds = 0\n[grid]\ndelay = [0]\n", "key 'sweep.seeds' = 0"),
    ("[sweep]\ntarget = 'board'\n[grid]\ndelay = [0]\n", "key 'sweep.target' = 'board'"),
    ("[sweep]\nduration_s = 0.001\n[grid]\ndelay = [0]\n", "shorter than one sample"),
])
def test_a_bad_spec_is_one_line_before_any_work(tmp_path, text, expect):
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    res = sweep(str(spec), "--out", str(tmp_path / "out"), cwd=tmp_path, timeout=60)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and expect in lines[0], res.stderr
    assert not (tmp_path / "out").exists()


def test_a_vmcu_sweep_agrees_with_the_sil_points_it_shares(tmp_path):
    """The firmware in virtual MCUs (one per worker, built once per parameter set): the
    same figures as the host build of the core, to the bit. (paper-delay2: its estimator
    stays within the core's own trig series; a push beyond them reaches libm's atan2f, whose
    last bits differ between avr-libc and glibc, docs/firmware.md.)"""
    figures = ("fell", "max_abs_pitch_deg", "rms_pitch_deg", "max_abs_torque_nm",
               "max_abs_duty", "max_abs_est_error_deg", "saturated_steps", "steps")
    text = ('[sweep]\nscenario = "paper-delay2"\ntarget = "{t}"\nduration_s = 2.0\n'
            'seeds = [3]\n[grid]\ncontroller = ["mpc", "mpc+tdc"]\ndelay = [0, 2]\n')
    rows = {}
    for target in ("sil", "vmcu"):
        spec = tmp_path / f"{target}.toml"
        spec.write_text(text.format(t=target))
        res = sweep(str(spec), "--workers", "2", "--out", str(tmp_path / target), cwd=tmp_path)
        assert res.returncode == 0, res.stderr
        table = pq.read_table(tmp_path / target / "results.parquet").to_pylist()
        rows[target] = {(r["controller"], r["delay"]): r for r in table}
    assert len(rows["vmcu"]) == 4 and all(r["error"] == "" for r in rows["vmcu"].values())
    for key, hil in rows["vmcu"].items():
        assert hil["deadline_misses"] == 0 and hil["fw_cycles.p50"] > 1000
        for f in figures:
            assert hil[f] == rows["sil"][key][f], (key, f)


def test_rows_of_one_batch_with_different_keys_keep_every_column(tmp_path):
    """A batch whose first row lacks a figure (a point without events has no recovery)
    keeps that figure of the others."""
    from hil_bench.sweep.results import ResultStore

    store = ResultStore(tmp_path / "results.parquet")
    store.append([{"point_id": "a", "fell": False},
                  {"point_id": "b", "fell": False, "recovered_within_s": 0.4}])
    store.compact()
    rows = pq.read_table(tmp_path / "results.parquet").to_pylist()
    assert rows == [{"point_id": "a", "fell": False, "recovered_within_s": None},
                    {"point_id": "b", "fell": False, "recovered_within_s": 0.4}]
