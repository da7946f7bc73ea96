"""Runs never lose data: a run owns its directory, output paths are checked before any
work, a full disk is one line and a readable directory, concurrent runs and builds are safe,
ports are exclusive, and what the MCU sends is checked."""

from __future__ import annotations

import contextlib
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from fake_mcu import FakeMcu, hello_for
from waits import wait_for, wait_for_rows

from hil_bench.records import load_arrays
from hil_bench.viz.rerun_log import count_rows


def cli(*args: str, cwd: Path, timeout: float = 120, **popen) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil_bench", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, **popen)


def one_line(res: subprocess.CompletedProcess, code: int, expect: str) -> str:
    assert res.returncode == code, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], res.stderr
    assert "Traceback" not in res.stderr
    return lines[0]


def complete(run_dir: Path) -> dict:
    """A run directory as every stop must leave it: summary, arrays with exactly its rows,
    a rerun recording that reads back."""
    s = json.loads((run_dir / "summary.json").read_text())
    arr = load_arrays(run_dir)
    assert len(arr) == s["steps"]
    if (run_dir / "recording.rrd").exists():
        # an entity with no row is not in the counts: a disk that filled before rerun's
        # writer had written even the static row (a SIL run fills 1 MB in a tenth of a
        # second) leaves a recording of the header alone
        rows = count_rows(run_dir / "recording.rrd").get("/pitch/plant", 0)
        full = any(m in (s["error"] or "") for m in ("left on", "too large"))
        assert rows <= len(arr) + 1 if full else rows == len(arr) + 1  # a full disk: what fit
    assert not list(run_dir.glob("*.tmp")) and not list(run_dir.glob(".*.tmp"))
    return s


# --- a run owns its directory ------------------------------------------------------------


def test_eight_runs_at_once_into_default_directories_get_eight_complete_ones(tmp_path):
    """The same second, the same scenario: hil-bench run's default directory names."""
    procs = [subprocess.Popen([sys.executable, "-m", "hil_bench", "run", "--mode", "lockstep",
                               "--duration", "0.5", "--quiet", "--seed", str(i)], cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(8)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    dirs = sorted((tmp_path / "runs").iterdir())
    assert len(dirs) == 8 and len({d.name for d in dirs}) == 8
    seeds = sorted(complete(d)["seed"] for d in dirs)
    assert seeds == list(range(8))  # each run's own rows, none overwritten
    print(f"\n8 runs at once: {', '.join(d.name for d in dirs[:3])}, ...")


def test_a_second_run_into_the_same_directory_is_refused_and_the_first_completes(tmp_path):
    out = tmp_path / "same"
    first = subprocess.Popen([sys.executable, "-m", "hil_bench", "sim", "--duration", "1000",
                              "--out", str(out)], cwd=tmp_path, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    wait_for((out / "scenario.toml").exists, "the first run's directory", proc=first)
    second = cli("sim", "--duration", "1", "--out", str(out), cwd=tmp_path)
    one_line(second, 2, f"--out {out}: exists")
    assert first.poll() is None  # still running: the refusal came first
    first.communicate(timeout=120)
    assert first.returncode == 0
    assert complete(out)["steps"] == 100_000


def test_an_existing_directory_of_the_user_s_is_never_touched(tmp_path, root):
    mine = tmp_path / "config"
    mine.mkdir()
    (mine / "vehicle.toml").write_text("# my comments\n")
    for extra in ([], ["--force"]):
        res = cli("sim", "--duration", "1", "--out", str(mine), *extra, cwd=tmp_path)
        one_line(res, 2, f"--out {mine}")
        assert [p.name for p in mine.iterdir()] == ["vehicle.toml"]
        assert (mine / "vehicle.toml").read_text() == "# my comments\n"


def test_force_replaces_only_a_finished_run(tmp_path):
    out = tmp_path / "r"
    assert cli("sim", "--duration", "1", "--seed", "1", "--out", str(out), cwd=tmp_path
               ).returncode == 0
    one_line(cli("sim", "--duration", "1", "--out", str(out), cwd=tmp_path), 2, "--force")
    res = cli("sim", "--duration", "2", "--seed", "2", "--out", str(out), "--force", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    s = complete(out)
    assert s["seed"] == 2 and s["steps"] == 200


def test_every_file_of_a_run_is_renamed_into_place(tmp_path):
    """Nothing of a run is written under its final name but the arrays (which grow, their
    header always true): JSON and TOML go through a temporary file, the rerun recording is
    recording.rrd.part until it is complete."""
    import hil_bench

    names: list[str] = []
    real_replace = os.replace

    def spy(src, dst):  # type: ignore[no-untyped-def]
        names.append(Path(dst).name)
        return real_replace(src, dst)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(os, "replace", spy)
        hil_bench.run("push", duration=0.5, out=tmp_path / "r")
    assert set(names) >= {"scenario.toml", "vehicle.toml", "controller.toml", "firmware.json",
                          "summary.json", "recording.rrd"}


# --- output paths checked before any work --------------------------------------------------


@pytest.mark.parametrize("args, expect", [
    (["--out", "FILE"], "exists and is not a directory"),
    (["--out", "FILE/run"], "a part of the path is a file"),
    (["--out", "/proc/hil-bench-run"], "--out /proc/hil-bench-run: cannot create it"),
    (["--json", "DIR"], "is a directory; give a file name"),
    (["--json", "/proc/hil-bench.json"], "--json /proc: cannot write there"),
])
def test_output_paths_are_checked_before_any_work(tmp_path, args, expect):
    (tmp_path / "FILE").write_text("mine\n")
    (tmp_path / "DIR").mkdir()
    args = [str(tmp_path / a) if a in ("FILE", "FILE/run", "DIR") else a for a in args]
    for command in (["sim"], ["run", "--mode", "lockstep"]):
        res = cli(*command, "--duration", "30", *args, cwd=tmp_path)
        one_line(res, 2, expect)
    assert (tmp_path / "FILE").read_text() == "mine\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["DIR", "FILE"]  # no runs/


def test_reproduce_and_bench_check_their_output_directory_first(tmp_path):
    (tmp_path / "FILE").write_text("mine\n")
    one_line(cli("reproduce", "--out", str(tmp_path / "FILE"), cwd=tmp_path), 2,
             "is a file, not a directory")
    one_line(cli("bench", "--out", str(tmp_path / "FILE"), cwd=tmp_path), 2,
             "is a file, not a directory")
    one_line(cli("bench", "--only", "soak", "--soak-minutes", "-1", cwd=tmp_path), 2,
             "--soak-minutes -1: must be a positive number")
    assert (tmp_path / "FILE").read_text() == "mine\n"


def test_a_read_only_file_system_is_one_line(tmp_path):
    with small_fs(tmp_path / "ro", "1m", read_only=True) as ro:
        res = cli("sim", "--duration", "1", "--out", str(ro / "r"), cwd=tmp_path)
        one_line(res, 2, f"--out {ro / 'r'}: cannot create it")


# --- full disk ------------------------------------------------------------------------------


@contextlib.contextmanager
def small_fs(where: Path, size: str, read_only: bool = False) -> Iterator[Path]:
    """A tmpfs of ``size`` mounted at ``where`` (as root); skipped where mounting is not
    allowed (tests below fall back to a file-size limit there)."""
    where.mkdir()
    opts = f"size={size}" + (",ro" if read_only else "")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _fsize_limit(limit: int):  # noqa: ANN202 - a preexec_fn
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of death
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


@pytest.mark.parametrize("command", [["sim", "--duration", "1000"],
                                     ["run", "--mode", "lockstep", "--duration", "1000"]])
def test_a_disk_that_fills_mid_run_stops_it_with_one_line_and_a_readable_directory(
        tmp_path, command):
    with contextlib.ExitStack() as stack:
        try:
            disk = stack.enter_context(small_fs(tmp_path / "disk", "1m"))
            popen: dict = {}
        except pytest.skip.Exception:  # no mount: a file-size limit fails writes the same way
            disk = tmp_path
            popen = {"preexec_fn": _fsize_limit(700_000)}
        out = disk / "r"
        quiet = ["--quiet"] if command[0] == "run" else []
        res = cli(*command, *quiet, "--out", str(out), cwd=tmp_path, **popen)
        line = one_line(res, 1, str(out))
        assert "No space left" in line or "left on the device" in line or "too large" in line
        s = complete(out)
        assert 500 < s["steps"] < 100_000 and s["error"] and not s["completed"]
        print(f"\n{command[0]}: {line} ({s['steps']} rows kept)")


def test_a_disk_too_small_for_a_run_leaves_nothing(tmp_path):
    with small_fs(tmp_path / "disk", "64k") as disk:
        for command in (["sim", "--duration", "10"], ["run", "--mode", "lockstep",
                                                       "--duration", "3", "--quiet"]):
            res = cli(*command, "--out", str(disk / "r"), cwd=tmp_path)
            one_line(res, 1, str(disk / "r"))
            assert list(disk.iterdir()) == []


def test_the_arrays_file_grows_with_the_run_not_before_it(tmp_path):
    """A long --duration costs nothing up front: the file is a chunk of rows at the start,
    and what a reader of an interrupted run gets is what it holds."""
    from hil_bench.records import CHUNK_ROWS, DTYPE, HEADER_LEN, NAMES, ArrayRecorder

    rec = ArrayRecorder(tmp_path / "arrays.npy")
    assert (tmp_path / "arrays.npy").stat().st_size == HEADER_LEN + CHUNK_ROWS * DTYPE.itemsize
    row = dict.fromkeys(NAMES, 0)
    for k in range(CHUNK_ROWS + 5):
        rec.write({**row, "k": k})
    assert len(load_arrays(tmp_path)) == CHUNK_ROWS + 5  # readable while it runs
    rec.close()
    size = (tmp_path / "arrays.npy").stat().st_size
    assert size == HEADER_LEN + (CHUNK_ROWS + 5) * DTYPE.itemsize


# --- concurrent builds and busy ports --------------------------------------------------------


def test_concurrent_first_builds_of_one_parameter_set_all_succeed(tmp_path, root):
    """20 tries, each three processes building the same never-built firmware at once."""
    from hil_bench.config import load_run
    from hil_bench.params import params_for_run, params_hash

    code = ("import sys; from hil_bench.config import load_run; "
            "from hil_bench.runner.targets import firmware_for; "
            "print(firmware_for(load_run(sys.argv[1]), 500000))")
    settings = (root / "config" / "controller.toml").read_text()
    failures, built = 0, []
    try:
        for i in range(20):  # a parameter set of its own each time: a first build
            ctl = tmp_path / f"controller{i}.toml"
            ctl.write_text(re.sub(r"tilt_cutoff_deg = [0-9.]+", f"tilt_cutoff_deg = 30.{i:03d}",
                                  settings))
            sc = tmp_path / f"build{i}.toml"
            sc.write_text(f'controller_settings = "{ctl}"\n')
            h = params_hash(params_for_run(load_run(str(sc))))
            built.append(root / "firmware" / "build" / f"avr-{h:08x}-500000")
            assert not built[-1].exists()
            procs = [subprocess.Popen([sys.executable, "-c", code, str(sc)], cwd=root,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                     for _ in range(3)]
            results = [p.communicate(timeout=120) for p in procs]
            failures += sum(p.returncode != 0 for p in procs)
            elfs = {out.strip() for out, _ in results}
            assert len(elfs) == 1 and Path(elfs.pop()).stat().st_size > 0, results
    finally:
        for d in built:  # leave the build cache as it was, so the next run builds again
            shutil.rmtree(d, ignore_errors=True)
    print(f"\nconcurrent first builds: 20 tries x 3 processes, {failures} failures")
    assert failures == 0


def test_a_busy_port_is_one_line_and_no_run_directory(tmp_path):
    from hil_bench.link import open_transport

    with FakeMcu() as mcu:
        holder = open_transport(mcu.device)  # another bench has it
        res = cli("run", "--port", mcu.device, "--duration", "1", "--out",
                  str(tmp_path / "r"), cwd=tmp_path)
        one_line(res, 2, f"{mcu.device} is in use by another process")
        holder.close()
    assert not (tmp_path / "r").exists()


# --- what the MCU sends is checked ------------------------------------------------------------


@pytest.mark.parametrize("mcu, expect", [
    (FakeMcu(hello=hello_for(f_cpu=0)), "HELLO field f_cpu = 0: not a clock rate"),
    (FakeMcu(hello=hello_for(mode=7)), "HELLO field mode = 7"),
    (FakeMcu(duty=-32768), "ACTUATE field duty_l = -32768: beyond full scale"),
])
def test_an_impossible_value_from_the_mcu_is_one_line_exit_1_and_a_complete_directory(
        tmp_path, mcu, expect):
    out = tmp_path / "r"
    with mcu:
        res = cli("run", "--port", mcu.device, "--duration", "1", "--quiet", "--out", str(out),
                  cwd=tmp_path)
    one_line(res, 1, expect)
    s = complete(out)
    assert expect in s["error"] and not s["completed"]


# --- the scenario's [faults] table, and the smaller items -------------------------------------


def test_the_scenario_faults_table_is_used_and_kept_in_the_run_directory(tmp_path, root):
    sc = tmp_path / "lossy.toml"
    sc.write_text((root / "config/scenarios/push.toml").read_text()
                  + "\n[faults]\ndrop = 0.02\nseed = 5\n")
    out = tmp_path / "r"
    res = cli("run", "--scenario", str(sc), "--mode", "lockstep", "--duration", "2", "--quiet",
              "--out", str(out), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    s = complete(out)
    assert s["faults"]["faults_tx"]["dropped"] > 0 and s["resent_frames"] > 0
    assert s["scenario"] == "lossy"
    again = cli("sim", "--scenario", str(out / "scenario.toml"), "--duration", "0.5", "--out",
                str(tmp_path / "again"), cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert complete(tmp_path / "again")["scenario"] == "lossy"  # named as the run it repeats
    (tmp_path / "bad.toml").write_text("[faults]\ndorp = 0.1\n")
    one_line(cli("sim", "--scenario", str(tmp_path / "bad.toml"), cwd=tmp_path), 2,
             "bad.toml: faults: unknown key 'dorp'")


@pytest.mark.parametrize("args, code, expect", [
    (["run", "--baud", "7"], 2, "--baud 7: the atmega328p's USART at 16 MHz cannot make it"),
    (["run", "--baud", "12345678"], 2, "exact rates: 250000, 500000, 1000000, 2000000"),
    (["sim", "--duration", "0.001"], 2, "--duration 0.001: shorter than one sample (10 ms"),
    (["run", "--duration", "0.004"], 2, "shorter than one sample"),
    (["run", "--quiet", "--faults", "drop=1.0", "--duration", "1"], 1,
     "no HELLO from the MCU after 4 tries of 0.5 s (with the link faults drop=1"),
    (["vmcu", "--step-ms", "nan"], 2, "--step-ms nan: must be a number of milliseconds"),
    (["vmcu", "--elf", "TESTFW/echo.elf", "--link", "/nonexistent/dir/tty"], 2,
     "--link /nonexistent/dir/tty: cannot create it"),
])
def test_the_smaller_items_each_give_their_line(tmp_path, testfw, args, code, expect):
    args = [a.replace("TESTFW", str(testfw)) for a in args]
    res = cli(*args, cwd=tmp_path, timeout=60)
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.startswith("hil-bench: error")]
    assert res.returncode == code and len(lines) == 1 and expect in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_dashboard_png_into_a_directory_is_refused(tmp_path, run_cli):
    run = tmp_path / "r"
    assert run_cli("sim", "--duration", "0.5", "--out", str(run)).returncode == 0
    res = run_cli("dashboard", str(run), "--png", str(tmp_path))
    one_line(res, 2, "is a directory; give a file name")


# --- issue 19: --json's directories, long scenario names, the printed replay command --------


def test_json_directories_are_checked_not_created_before_work(tmp_path):
    """A command that exits 2 leaves nothing; one that writes its --json makes its
    directories then."""
    for command in (["sim", "--duration", "0.001"], ["run", "--duration", "0.004"]):
        res = cli(*command, "--json", str(tmp_path / "newdir/deep/s.json"), cwd=tmp_path)
        one_line(res, 2, "shorter than one sample")
        assert list(tmp_path.iterdir()) == []
    res = cli("sim", "--duration", "0.5", "--json", str(tmp_path / "newdir/deep/s.json"),
              cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "newdir/deep/s.json").read_text())["steps"] == 50


def test_a_scenario_with_a_long_file_name_gets_a_default_run_directory(tmp_path, root):
    """245 characters are a legal file name; with the time and the target before and after
    it, they were not a legal directory name. Two such names that differ only at their end
    still get directories of their own names."""
    text = (root / "config/scenarios/paper-delay2.toml").read_text()
    names = ["a" * 244 + "1", "a" * 244 + "2"]
    for name in names:
        (tmp_path / f"{name}.toml").write_text(text)
        res = cli("run", "--mode", "lockstep", "--duration", "0.3", "--quiet", "--scenario",
                  str(tmp_path / f"{name}.toml"), cwd=tmp_path)
        assert res.returncode == 0, res.stderr
    dirs = sorted((tmp_path / "runs").iterdir())
    assert len(dirs) == 2 and all(len(d.name.encode()) <= 100 for d in dirs)
    stems = {re.sub(r"-vmcu(-\d+)?$", "", d.name.split("-", 2)[2]) for d in dirs}
    assert len(stems) == 2 and all(s.startswith("a" * 40) for s in stems), stems
    assert sorted(complete(d)["scenario"] for d in dirs) == names


def test_the_printed_replay_command_can_be_pasted_into_a_shell(tmp_path, root):
    import shlex

    (tmp_path / "my ride.toml").write_text((root / "config/scenarios/push.toml").read_text())
    res = cli("run", "--mode", "lockstep", "--duration", "0.3", "--quiet", "--scenario",
              str(tmp_path / "my ride.toml"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("recording: "))
    words = shlex.split(line.split("open it with: ", 1)[1].rstrip(")"))
    assert words[:2] == ["hil-bench", "replay"] and len(words) == 3, line
    assert (tmp_path / words[2] / "recording.rrd").is_file() and " " in words[2]


def _cut_copy(run: Path, to: Path, size: int | None = None, data: bytes | None = None) -> Path:
    """A copy of a run directory whose arrays.npy is cut to ``size`` bytes (or is ``data``)."""
    shutil.copytree(run, to)
    arrays = to / "arrays.npy"
    if data is not None:
        arrays.write_bytes(data)
    else:
        os.truncate(arrays, size)
    return to


@pytest.mark.parametrize("how", ["empty", "header cut", "not a .npy"])
def test_an_unreadable_arrays_file_is_one_line_naming_it_exit_1(tmp_path, how):
    """np.load's tracebacks were `mmap length is greater than file size`, `EOFError`."""
    from hil_bench.errors import RunError

    run = tmp_path / "r"
    assert cli("sim", "--duration", "0.5", "--out", str(run), cwd=tmp_path).returncode == 0
    cut = {"empty": dict(size=0), "header cut": dict(size=100),
           "not a .npy": dict(data=b"garbage " * 1000)}[how]
    bad = _cut_copy(run, tmp_path / "bad", **cut)
    res = cli("dashboard", str(bad), "--png", str(tmp_path / "x.png"), cwd=tmp_path,
              env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
    one_line(res, 1, f"{bad / 'arrays.npy'}: not a readable recording")
    assert not (tmp_path / "x.png").exists()
    with pytest.raises(RunError, match="arrays.npy: not a readable recording"):
        load_arrays(bad)


def test_an_arrays_file_cut_inside_its_rows_gives_the_rows_it_holds(tmp_path):
    """Cut in the middle of row 31 of 50 (a copy that stopped): the 30 whole rows are read,
    and the reader is told the file is short of what its header counts."""
    from hil_bench.records import DTYPE, HEADER_LEN

    run = tmp_path / "r"
    assert cli("sim", "--duration", "0.5", "--out", str(run), cwd=tmp_path).returncode == 0
    bad = _cut_copy(run, tmp_path / "bad", size=HEADER_LEN + 30 * DTYPE.itemsize + 7)
    with pytest.warns(UserWarning, match="cut short: it holds 30 of the 50 rows"):
        arr = load_arrays(bad)
    assert list(arr["k"]) == list(range(30))
    assert arr.tobytes() == load_arrays(run)[:30].tobytes()  # the same rows, to the bit
    res = cli("dashboard", str(bad), "--png", str(tmp_path / "x.png"), cwd=tmp_path,
              env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
    assert res.returncode == 0, res.stderr
    assert "30 samples" in res.stdout and "cut short: it holds 30 of the 50" in res.stderr


def test_a_disk_filled_by_another_process_keeps_the_hil_run_s_recording(tmp_path):
    """Another process takes the last byte while a HIL run records: the run stops with one
    line, and its rerun recording is kept and reads back (it was deleted, and a file cut
    inside its last message is one rerun refuses whole)."""
    with small_fs(tmp_path / "disk", "8m") as disk:
        out = disk / "r"
        proc = subprocess.Popen([sys.executable, "-m", "hil_bench", "run", "--mode", "lockstep",
                                 "--duration", "1000", "--quiet", "--out", str(out)],
                                cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            wait_for_rows(out, 200, proc)
            with contextlib.suppress(OSError), open(disk / "filler", "wb") as fh:
                while True:  # until ENOSPC
                    fh.write(b"\0" * 65536)
                    fh.flush()
            _, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == 1, err
        assert len(err.strip().splitlines()) == 1 and str(out) in err, err
        s = json.loads((out / "summary.json").read_text())
        assert s["error"] and not s["completed"] and len(load_arrays(out)) == s["steps"]
        assert not (out / "recording.rrd.part").exists()
        rows = count_rows(out / "recording.rrd")["/pitch/plant"] - 1  # less its static row
        assert 200 <= rows <= s["steps"], (rows, s["steps"])
        print(f"\nfilled by another process: {err.strip()}; {s['steps']} rows in the arrays, "
              f"{rows} in the recording")


def test_a_scenario_name_with_a_slash_gets_a_default_run_directory(tmp_path, root):
    """A `name` key may hold a `/`, which made the default name a path into nowhere."""
    (tmp_path / "s.toml").write_text('name = "left/right"\n'
                                     + (root / "config/scenarios/push.toml").read_text())
    res = cli("run", "--mode", "lockstep", "--duration", "0.3", "--quiet", "--scenario",
              str(tmp_path / "s.toml"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    (run,) = (tmp_path / "runs").iterdir()
    assert run.name.endswith("-left_right-vmcu") and complete(run)["scenario"] == "left/right"


def test_a_new_arrays_file_has_its_header_before_it_has_its_name(tmp_path):
    """A reader of a live run (the dashboard, started before the run's first row) saw an
    empty arrays.npy for a moment: `not a readable recording`. Every write of the header
    now happens while the name is free, the first one at least."""
    from hil_bench.records import ArrayRecorder, open_arrays

    seen: list[bool] = []
    real_pwrite = os.pwrite

    def spy(fd, data, offset):  # type: ignore[no-untyped-def]
        seen.append((tmp_path / "arrays.npy").exists())
        return real_pwrite(fd, data, offset)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(os, "pwrite", spy)
        rec = ArrayRecorder(tmp_path / "arrays.npy")
    assert seen == [False]  # the header was there before the name
    arr, counted = open_arrays(tmp_path / "arrays.npy")
    assert counted == len(arr) > 0
    rec.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["arrays.npy"]
