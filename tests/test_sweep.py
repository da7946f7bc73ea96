"""hil-bench sweep on a real Dask cluster: results equal the single runs, resume, a killed
sweep completes every point once, failures are rows, an existing scheduler, bad specs."""

from __future__ import annotations

import contextlib
import http.server
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import psutil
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


def sweep(*args: str, cwd: Path, timeout: float = 300,
          env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil_bench", "sweep", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, env=env)


def test_a_local_sweep_leaves_no_dask_scratch_space_behind(tmp_path):
    """The local cluster's workers keep their scratch space (and Dask's lock files) in a
    directory of the sweep's own, gone with it; it was dask-scratch-space in the TMPDIR."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC.format(duration=0.5).replace("seeds = 2", "seeds = 1"))
    res = sweep(str(spec), "--workers", "1", "--out", str(tmp_path / "out"), cwd=tmp_path,
                env={**os.environ, "TMPDIR": str(tmp)})
    assert res.returncode == 0, res.stderr
    assert list(tmp.iterdir()) == []


def rows_in(d: Path) -> int:
    """Rows in DIR/results.parquet and DIR/.journal/ (0 while there is none)."""
    files = [d / "results.parquet", *sorted((d / ".journal").glob("part-*.parquet"))]
    n = 0
    for f in files:
        with contextlib.suppress(OSError, ValueError):  # not there yet, or renamed away
            n += pq.read_table(f).num_rows
    return n


class Running:
    """``hil-bench sweep ARGS`` started in its own process group, stderr read as it comes."""

    def __init__(self, *args: str, cwd: Path) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "hil_bench", "sweep", *args],
                                     cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, start_new_session=True)
        self.err: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:  # type: ignore[union-attr]
            self.err.append(line)

    def stderr(self) -> str:
        return "".join(self.err)

    def finish(self, timeout: float) -> tuple[int, str, str]:
        """The exit code, stdout and stderr once it ends within ``timeout``."""
        out, _ = self.proc.communicate(timeout=timeout)
        self._reader.join(10)
        return self.proc.returncode, out, self.stderr()

    def kill(self) -> None:
        """What is left of it and its workers (a test that failed midway)."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.communicate(timeout=30)


def stop_all(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def scheduler(tmp_path: Path) -> Iterator[str]:
    """A real ``dask scheduler`` on 127.0.0.1 (no dashboard, no worker): its address."""
    sched_file = tmp_path / "scheduler.json"
    proc = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                             "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                             "--scheduler-file", str(sched_file)], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "DASK_TEMPORARY_DIRECTORY": str(tmp_path)})
    try:
        wait_for(sched_file.exists, "the scheduler's file", 60)
        wait_for(lambda: sched_file.read_text().strip(), "the scheduler's address", 10)
        yield json.loads(sched_file.read_text())["address"]
    finally:
        stop_all([proc])


def start_worker(address: str, cwd: Path) -> subprocess.Popen:
    """A real ``dask worker`` (its nanny in this process, the worker a child of it)."""
    return subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                             "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                             "--local-directory", str(cwd)],
                            cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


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


def test_a_small_sweep_without_workers_runs_in_its_own_process(tmp_path):
    """No --workers, no --scheduler, under 2 s of lanes: no cluster; the rows are the single
    runs' all the same. With --workers, the same sweep starts its cluster."""
    spec = write_spec(tmp_path)
    res = sweep(str(spec), "--out", str(tmp_path / "out"), "--json", str(tmp_path / "s.json"),
                cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "in this process (too small for a cluster)" in res.stdout
    s = json.loads((tmp_path / "s.json").read_text())
    assert (s["engine"], s["scheduler"], s["computed"], s["failed"]) == ("local", None, 16, 0)
    by_id = {r["point_id"]: r for r in pq.read_table(tmp_path / "out" / "results.parquet")
             .to_pylist()}
    for p in points(load_spec(spec)):
        single = run_config(p.cfg).summary
        assert all(by_id[p.point_id][k] == single[k] for k in ("max_abs_pitch_deg", "fell",
                                                                 "rms_pitch_deg", "steps"))
    res = sweep(str(spec), "--workers", "1", "--out", str(tmp_path / "dask"), "--json",
                str(tmp_path / "d.json"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "d.json").read_text())["engine"] == "dask"


def test_a_killed_sweep_resumes_and_completes_every_point_once(tmp_path):
    spec = write_spec(tmp_path, duration=2000.0, name="long")  # ~0.3 s a point in lanes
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
    kept = rows_in(out)  # results.parquet and the journal, which can hold the last 5 s
    res = sweep(str(spec), "--workers", "2", "--out", str(out), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert f"{16 - kept} computed (0 failed), {kept} already done" in res.stdout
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


def test_an_existing_scheduler_runs_the_sweep_and_the_json_names_it(tmp_path, scheduler):
    worker = start_worker(scheduler, tmp_path)
    try:
        spec = write_spec(tmp_path)
        res = sweep(str(spec), "--scheduler", scheduler, "--out", str(tmp_path / "out"),
                    "--json", str(tmp_path / "s.json"), cwd=tmp_path)
        assert res.returncode == 0, res.stderr
        s = json.loads((tmp_path / "s.json").read_text())
        assert s["scheduler"] == scheduler and s["computed"] == 16 and s["workers"] == 1
    finally:
        stop_all([worker])


@pytest.mark.parametrize("text, expect", [
    ("[sweep]\nscenaro = 'x'\n[grid]\ndelay = [0]\n", "unknown key 'sweep.scenaro'"),
    ("[sweep]\n[grid]\n", "the grid is empty"),
    ("[grid]\n'mismatch.mass' = [1.0, 20.0]\n", "key 'mismatch.mass' = 20.0 is out of range"),
    ("[grid]\n'mpc.kp' = [1.0]\n", "unknown key 'mpc.kp'"),
    ("[grid]\ndelay = 2\n", "key 'grid.delay' must be a non-empty list"),
    ("[sweep]\nseeds = 0\n[grid]\ndelay = [0]\n", "key 'sweep.seeds' = 0"),
    ("[sweep]\ntarget = 'board'\n[grid]\ndelay = [0]\n", "key 'sweep.target' = 'board'"),
    ("[sweep]\nduration_s = 0.001\n[grid]\ndelay = [0]\n", "shorter than one sample"),
    # defect 7: a repeated value would be two rows of one point
    ("[grid]\ndelay = [1, 1]\n", "key 'grid.delay' repeats the value 1:"),
    ("[grid]\n'mismatch.mass' = [1, 1.0]\n", "key 'grid.mismatch.mass' repeats the value 1.0"),
    # defect 8: two keys for one value, whatever the spelling
    ("[grid]\ncontroller = ['mpc']\n'controller.mode' = ['hmpc']\n",
     "keys 'grid.controller' and 'grid.controller.mode' set the same value"),
    ("[grid]\n'body.M' = [100.0]\n'vehicle.body.M' = [90.0]\n",
     "keys 'grid.body.M' and 'grid.vehicle.body.M' set the same value"),
    ("[grid]\n'mpc.k_pitch' = [1.0]\n'controller_settings.mpc.k_pitch' = [2.0]\n",
     "set the same value"),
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


def test_resumed_computes_only_the_points_its_store_lacks(tmp_path):
    """The one resume loop (hil-bench sweep and the scripts): a second call with one new
    point and one repeated computes the new one alone; a point whose recorded run lost its
    arrays is computed again, and its run directory is whole again."""
    from hil_bench.config import load_run
    from hil_bench.records import ARRAYS_FILE
    from hil_bench.sweep.resume import pending, resumed
    from hil_bench.sweep.spec import seeded

    cfg = load_run("paper-delay2", duration_s=1.0)
    first = seeded(cfg, {"case": "a"}, [1, 2], "sil")
    assert len({p.point_id for p in first}) == 2 and [p.seed for p in first] == [1, 2]
    out, record = tmp_path / "out", tmp_path / "points"
    rows = resumed(first, "sil", out, workers=1, record=record)
    assert set(rows) == {p.point_id for p in first}
    third = seeded(cfg, {"case": "a"}, [3], "sil")
    assert pending(first + third + first[:1], set(rows)) == third
    rows = resumed(first + third + first[:1], "sil", out, workers=1)
    table = pq.read_table(out / "results.parquet")
    assert table.num_rows == 3 and set(rows) == {p.point_id for p in first + third}
    (record / first[0].point_id / ARRAYS_FILE).unlink()
    assert pending(first, set(rows), record) == first[:1]
    resumed(first, "sil", out, workers=1, record=record)
    assert (record / first[0].point_id / ARRAYS_FILE).exists()
    assert pq.read_table(out / "results.parquet").num_rows == 4  # that one point, again


# --- issue 19: a scheduler that is not one, signals, workers, damage, grids, two owners ---

QUICK = """[sweep]
scenario = "paper-delay2"
duration_s = 1.0
seeds = 1

[grid]
delay = [0, 2]
"""


class _Junk(threading.Thread):
    """A server that takes any connection and sends junk (as a port of another program may)."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]

    def run(self) -> None:
        with contextlib.suppress(OSError):
            while True:
                conn, _ = self.sock.accept()
                conn.sendall(b"\xff" * 64 + b"junk" * 1000)


@pytest.fixture
def not_dask() -> Iterator[dict[str, str]]:
    """Two real servers that are not Dask schedulers: an HTTP server (takes the connection,
    waits for a request) and a junk server; their addresses."""
    web = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    threading.Thread(target=web.serve_forever, daemon=True).start()
    junk = _Junk()
    junk.start()
    yield {"http": f"tcp://127.0.0.1:{web.server_address[1]}",
           "junk": f"tcp://127.0.0.1:{junk.port}"}
    web.shutdown()
    web.server_close()
    junk.sock.close()


@pytest.mark.parametrize("address, expect", [
    ("nonsense", "not a scheduler address (missing port number"),
    ("", "not a scheduler address (missing port number"),
    ("http://127.0.0.1:8787", "not a scheduler address (unknown address scheme 'http'"),
    ("http", "no Dask scheduler answered within"),
    ("junk", "not a Dask scheduler"),
])
def test_a_scheduler_that_is_not_one_is_one_line_soon_and_writes_nothing(
        tmp_path, not_dask, address, expect):
    """Defects 2 and 3: a bounded connect and handshake, exit 2, and no --out left."""
    spec = tmp_path / "quick.toml"
    spec.write_text(QUICK)
    t0 = time.monotonic()
    res = sweep(str(spec), "--scheduler", not_dask.get(address, address), "--out",
                str(tmp_path / "new" / "out"), cwd=tmp_path, timeout=120)
    took = time.monotonic() - t0
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and expect in lines[0], res.stderr
    assert not (tmp_path / "new").exists()
    assert took < 60, took  # the connect's bound is 6 s; the rest is start-up under load
    print(f"\n{address or '(empty)'}: exit 2 after {took:.1f} s: {lines[0]}")


def test_an_existing_directory_is_left_as_it_was_when_the_scheduler_fails(tmp_path,
                                                                         not_dask):
    spec = tmp_path / "quick.toml"
    spec.write_text(QUICK)
    out = tmp_path / "out"
    out.mkdir()
    res = sweep(str(spec), "--scheduler", not_dask["junk"], "--out", str(out), cwd=tmp_path,
                timeout=120)
    assert res.returncode == 2, res.stderr
    assert list(out.iterdir()) == []


@pytest.mark.parametrize("signals", [[signal.SIGINT], [signal.SIGTERM],
                                     [signal.SIGINT, signal.SIGINT]],
                         ids=["SIGINT", "SIGTERM", "SIGINT-twice"])
def test_a_sweep_whose_workers_died_says_so_and_stops_on_a_signal(tmp_path, scheduler,
                                                                 signals):
    """Defect 4: the worker and its nanny killed under an external scheduler; the sweep
    says that no worker is left, and a signal stops it within seconds with its results
    compacted and its summary written."""
    spec = tmp_path / "long.toml"
    spec.write_text(SPEC.format(duration=2000.0).replace("seeds = 2", "seeds = 4"))
    out = tmp_path / "out"
    worker = start_worker(scheduler, tmp_path)
    run = Running(str(spec), "--scheduler", scheduler, "--out", str(out), cwd=tmp_path)
    try:
        wait_for(lambda: rows_in(out) > 0, "the first rows")
        tree = psutil.Process(worker.pid)
        # the nanny first: killed after its worker, it would start a new one
        for p in [tree, *tree.children(recursive=True)]:
            p.kill()
        worker.wait(30)
        wait_for(lambda: "no worker is left" in run.stderr(), "the no-worker line", 60)
        t0 = time.monotonic()
        for sig in signals:
            run.proc.send_signal(sig)
        code, stdout, stderr = run.finish(timeout=60)
        took = time.monotonic() - t0
    finally:
        run.kill()
        stop_all([worker])
    assert code == 128 + signals[0], stderr
    assert took < 20, took  # a stop is seen within POLL_S; the rest is the client's close
    s = json.loads((out / "summary.json").read_text())
    assert s["stopped_by"] == signals[0].name and 0 < s["computed"] < 32
    assert pq.read_table(out / "results.parquet").num_rows == s["computed"]
    assert not list((out / ".journal").glob("part-*.parquet"))  # compacted
    assert f"stopped by {signals[0].name}" in stdout
    assert all(ln.startswith("sweep: ") for ln in stderr.splitlines() if ln.strip()), stderr
    print(f"\n{[sig.name for sig in signals]}: exit {code} {took:.1f} s after the signal, "
          f"{s['computed']} of 32 points written")


def test_no_worker_for_a_bounded_time_is_one_line(tmp_path, scheduler, monkeypatch, capsys):
    """A scheduler without workers: the wait says so at once and gives up after
    NO_WORKER_S (here 2 s) with a RunError, the points not started cancelled."""
    from distributed import Client

    from hil_bench.errors import RunError
    from hil_bench.runner.stop import StopSignals
    from hil_bench.sweep import engine
    from hil_bench.sweep.results import ResultStore

    monkeypatch.setattr(engine, "NO_WORKER_S", 2.0)
    spec = tmp_path / "quick.toml"
    spec.write_text(QUICK)
    todo = points(load_spec(spec))
    store = ResultStore(tmp_path / "results.parquet")
    with StopSignals(), Client(scheduler, timeout=30) as client:
        t0 = time.monotonic()
        with pytest.raises(RunError, match="no worker for 2 s"):
            engine.run_points(client, todo, "sil", store, None, engine.Progress(len(todo)))
        took = time.monotonic() - t0
        assert client.processing() == {} and not client.who_has()
    assert "no worker is left" in capsys.readouterr().err
    assert 2.0 <= took < 30, took


def test_a_result_lost_with_its_worker_is_waited_for_as_a_worker_is(tmp_path, scheduler,
                                                                   monkeypatch, capsys):
    """A batch that finished on a worker killed before its rows were fetched: Dask computes
    it again when a worker joins, and a plain result() waited for that for ever (the sweep
    hung, deaf to signals). The wait says no worker is left, gives up after NO_WORKER_S,
    and has the result once a worker joins."""
    from distributed import Client, wait

    from hil_bench.errors import RunError
    from hil_bench.runner.stop import StopSignals
    from hil_bench.sweep import engine

    monkeypatch.setattr(engine, "NO_WORKER_S", 2.0)
    workers = [start_worker(scheduler, tmp_path)]
    try:
        with StopSignals(), Client(scheduler, timeout=30) as client:
            fut = client.submit(sum, [1, 2], pure=False)
            wait(fut, timeout=60)
            tree = psutil.Process(workers[0].pid)
            for p in [tree, *tree.children(recursive=True)]:
                p.kill()
            workers[0].wait(30)
            wait_for(lambda: fut.status == "lost", "the result lost", 30)
            finished = engine._Finished(client, [fut])
            assert finished.next() is fut
            with pytest.raises(RunError, match="no worker for 2 s"):
                finished.result(fut)
            assert "no worker is left" in capsys.readouterr().err
            workers.append(start_worker(scheduler, tmp_path))
            client.wait_for_workers(1, timeout=60)
            assert finished.result(fut) == (True, 3)
    finally:
        stop_all(workers)


def test_workers_beyond_a_multiple_of_the_cpus_are_refused_before_any_work(tmp_path):
    """Defect 5: --workers 1000 on this machine is one line with the bound, exit 2."""
    spec = tmp_path / "quick.toml"
    spec.write_text(QUICK)
    from hil_bench.sweep.cluster import WORKERS_PER_CPU

    limit = WORKERS_PER_CPU * (os.cpu_count() or 1)
    res = sweep(str(spec), "--workers", "1000", "--out", str(tmp_path / "out"), cwd=tmp_path,
                timeout=60)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert f"--workers 1000: more than {limit}" in lines[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("when", [1, "half"])
def test_sigterm_during_the_local_clusters_start_stops_it_and_writes_nothing(tmp_path, when):
    """Defect 5: SIGTERM while the most workers allowed are starting (when the first worker
    process exists, or half of them): exit 143 within seconds, every process gone, and (no
    point begun) nothing written."""
    from hil_bench.sweep.cluster import WORKERS_PER_CPU

    n = WORKERS_PER_CPU * (os.cpu_count() or 1)
    spec = tmp_path / "quick.toml"
    spec.write_text(QUICK)
    out = tmp_path / "out"
    run = Running(str(spec), "--workers", str(n), "--out", str(out), cwd=tmp_path)
    want = 1 if when == 1 else n // 2
    seen: list[psutil.Process] = []

    def workers_started() -> bool:
        seen[:] = [p for p in psutil.Process(run.proc.pid).children(recursive=True)
                   if "spawn_main" in " ".join(p.cmdline())]
        return len(seen) >= want

    try:
        wait_for(workers_started, f"{want} worker processes")
        t0 = time.monotonic()
        run.proc.send_signal(signal.SIGTERM)
        code, stdout, stderr = run.finish(timeout=60)
        took = time.monotonic() - t0
    finally:
        run.kill()
    assert code == 143, stderr
    assert took < 30, took
    wait_for(lambda: not any(p.is_running() and p.status() != psutil.STATUS_ZOMBIE
                             for p in seen), "its workers' exit", 30)
    assert not out.exists()
    assert "stopped by SIGTERM" in stdout
    print(f"\nSIGTERM with {len(seen)} of {n} worker processes started: exit 143 after "
          f"{took:.1f} s")


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> tuple[Path, Path]:
    """A finished two-point sweep (its spec, its directory), to be copied and damaged."""
    base = tmp_path_factory.mktemp("finished")
    spec = base / "quick.toml"
    spec.write_text(QUICK)
    res = sweep(str(spec), "--workers", "1", "--out", str(base / "out"), cwd=base)
    assert res.returncode == 0, res.stderr
    return spec, base / "out"


def damage_journal(d: Path) -> Path:
    """A garbage journal part beside the results (as a crash of the machine could leave)."""
    (d / ".journal").mkdir(exist_ok=True)
    part = d / ".journal" / "part-1-1.parquet"
    part.write_bytes(b"\x00garbage\x00" * 10)
    return part


def truncate_results(d: Path) -> Path:
    path = d / "results.parquet"
    path.write_bytes(path.read_bytes()[:100])
    return path


@pytest.mark.parametrize("damage", [damage_journal, truncate_results])
def test_a_damaged_sweep_directory_is_refused_by_name_and_nothing_is_lost(tmp_path, finished,
                                                                         damage):
    """Defect 6: the damaged file named in one line, exit 1, every file as it was; once it
    is moved away, the resume computes its points again."""
    spec, done = finished
    d = tmp_path / "out"
    shutil.copytree(done, d)
    bad = damage(d)
    def files() -> dict[Path, bytes]:  # but the lock file, which holds its owner's pid
        return {p: p.read_bytes() for p in d.rglob("*") if p.is_file() and p.name != ".lock"}

    before = files()
    res = sweep(str(spec), "--workers", "1", "--out", str(d), cwd=tmp_path, timeout=120)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 1 and len(lines) == 1, res.stderr
    assert f"{bad}: damaged" in lines[0] and "move it out" in lines[0]
    assert files() == before
    bad.rename(tmp_path / "moved-away.parquet")
    res = sweep(str(spec), "--workers", "1", "--out", str(d), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    ids = pq.read_table(d / "results.parquet").column("point_id").to_pylist()
    assert sorted(ids) == sorted(p.point_id for p in points(load_spec(spec)))


def test_a_temporary_file_a_killed_sweep_left_does_not_block_its_resume(tmp_path, finished):
    spec, done = finished
    d = tmp_path / "out"
    shutil.copytree(done, d)
    (d / ".results.parquet.999.tmp").write_bytes(b"half a file")
    res = sweep(str(spec), "--out", str(d), cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "0 computed (0 failed), 2 already done" in res.stdout
    assert not (d / ".results.parquet.999.tmp").exists()


def test_a_second_sweep_into_the_same_directory_is_refused_at_once(tmp_path):
    """Defect 9: one owner per sweep directory; the second is one line (exit 2), and no
    raw Dask warning reaches either's terminal."""
    # 32 points of 2000 s (about 0.3 s each in lanes, 5 s in all on 2 workers): the first
    # sweep is still at work when the second starts, however loaded the machine
    spec = tmp_path / "long.toml"
    spec.write_text(SPEC.format(duration=2000.0).replace("seeds = 2", "seeds = 4"))
    out = tmp_path / "out"
    first = Running(str(spec), "--workers", "2", "--out", str(out), cwd=tmp_path)
    try:
        wait_for(lambda: rows_in(out) > 0, "the first sweep's rows")
        res = sweep(str(spec), "--workers", "2", "--out", str(out), cwd=tmp_path, timeout=120)
        first.proc.send_signal(signal.SIGTERM)
        code, _, first_err = first.finish(timeout=60)
    finally:
        first.kill()
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert f"another sweep (pid {first.proc.pid}) is writing there" in lines[0]
    assert code == 143, first_err
    assert all(ln.startswith("sweep: ") for ln in first_err.splitlines() if ln.strip()), \
        first_err
    ids = pq.read_table(out / "results.parquet").column("point_id").to_pylist()
    assert len(ids) == len(set(ids))


def test_the_local_cluster_listens_on_its_dask_ports_only(tmp_path):
    """Drift: no web server (Dask's scheduler serves one on 8787 even without a dashboard,
    each worker one on a free port): what listens, in this process and its workers, is
    the scheduler's, the nannies' and the workers' Dask ports on 127.0.0.1, nothing else."""
    from hil_bench.sweep.cluster import dask_client

    me = psutil.Process()

    def listening() -> set[tuple[str, int]]:
        out = set()
        for p in [me, *me.children(recursive=True)]:
            with contextlib.suppress(psutil.Error):
                out |= {(c.laddr.ip, c.laddr.port) for c in p.net_connections("tcp")
                        if c.status == psutil.CONN_LISTEN}
        return out

    before = listening()
    with dask_client(2, None) as client:
        info = client.scheduler_info()
        dask_ports = {info["address"], *info["workers"],
                      *(w["nanny"] for w in info["workers"].values())}
        expected = {("127.0.0.1", int(a.rsplit(":", 1)[1])) for a in dask_ports}
        now = listening() - before
    assert len(expected) == 5 and now == expected, now - expected


def test_a_point_s_id_is_the_hash_of_its_whole_configuration_as_before(tmp_path):
    """Point ids are built from pieces converted once per configuration; they must stay the
    hash of the whole configuration's sorted JSON, or an older sweep would not resume."""
    import dataclasses
    import hashlib

    from hil_bench.config import load_run
    from hil_bench.sweep.spec import seeded

    for name in ("scripted", "push"):
        for p in seeded(load_run(name), {}, [1, 2, 3], "sil"):
            c = p.cfg
            whole = {"target": "sil", "scenario": dataclasses.asdict(c.scenario),
                     "vehicle": dataclasses.asdict(c.vehicle),
                     "controller": dataclasses.asdict(c.controller)}
            text = json.dumps(whole, sort_keys=True, default=str)
            assert p.point_id == hashlib.sha256(text.encode()).hexdigest()[:16]
