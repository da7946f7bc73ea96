"""hil-bench export and Result.to_parquet/to_csv: a real SIL run's columns read back by pandas
and pyarrow equal arrays.npy exactly, with units in the metadata; refusals are one line and
leave nothing; docs/sweeps.md's pandas snippet runs on a real sweep's results."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.csv as pc
import pyarrow.parquet as pq
import pytest
from waits import wait_for

import hil_bench
from hil_bench.records import ARRAYS_FILE, COLUMNS, DTYPE, load_arrays


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> tuple[Path, hil_bench.Result]:
    """A real SIL run of 1 s with its directory (a push: every column moves)."""
    base = tmp_path_factory.mktemp("export")
    res = hil_bench.run("push", target="sil", duration=1.5, seed=3, out=base / "run",
                        rerun=False)
    return base / "run", res


def files(d: Path) -> set[str]:
    return {p.name for p in d.iterdir()}


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal values of equal type, NaN where NaN (float bits compared)."""
    return a.dtype == b.dtype and a.tobytes() == b.tobytes()


def test_parquet_read_by_pandas_and_pyarrow_equals_arrays_npy_to_the_bit(run_dir, run_cli,
                                                                          tmp_path):
    d, _ = run_dir
    out = tmp_path / "a.parquet"
    r = run_cli("export", str(d), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"written: {out}"
    arr = load_arrays(d)
    assert len(arr) == 150 and np.ptp(arr["pitch"]) > 0
    t = pq.read_table(out)
    df = pd.read_parquet(out)
    assert t.column_names == list(arr.dtype.names) == list(df.columns)
    for name in arr.dtype.names:
        assert same_bits(t[name].to_numpy(), arr[name]), name
        assert same_bits(df[name].to_numpy(), arr[name]), name
    assert np.isnan(arr["rtt_ms"]).all()  # SIL: NaN, kept as NaN (not null)
    assert t["rtt_ms"].null_count == 0


def test_parquet_metadata_has_every_columns_unit_and_the_runs_summary(run_dir, run_cli,
                                                                     tmp_path):
    d, _ = run_dir
    out = tmp_path / "a.parquet"
    assert run_cli("export", str(d), "--out", str(out)).returncode == 0
    schema = pq.read_schema(out)
    units = {f.name: f.metadata[b"unit"].decode() for f in schema}
    meanings = {f.name: f.metadata[b"meaning"].decode() for f in schema}
    assert meanings == {n: m for n, _, m in COLUMNS if n in units}
    assert units["t"] == "s" and units["pitch"] == "rad" and units["motor_torque"] == "N m"
    assert units["duty_act_l"] == "Q15" and units["rtt_ms"] == "ms" and units["k"] == ""
    assert units["accel_des"] == "rad/s^2"
    meta = schema.metadata
    summary = json.loads((d / "summary.json").read_text())
    assert json.loads(meta[b"hil_bench.summary"]) == summary
    assert meta[b"hil_bench.scenario"] == b"push"
    assert meta[b"hil_bench.target"] == b"sil"
    assert meta[b"hil_bench.controller"] == summary["controller"].encode()


def test_the_default_out_is_in_the_run_directory_and_a_forced_run_replaces_it(run_cli,
                                                                            tmp_path):
    """arrays.parquet beside arrays.npy is one of the run's files: the run directory stays
    a finished run that --force may replace (and the export goes with it)."""
    d = tmp_path / "run"
    hil_bench.run("paper-delay2", target="sil", duration=0.2, out=d, rerun=False)
    r = run_cli("export", str(d))
    assert r.returncode == 0, r.stderr
    assert (d / "arrays.parquet").is_file()
    hil_bench.run("paper-delay2", target="sil", duration=0.2, out=d, rerun=False, force=True)
    assert not (d / "arrays.parquet").exists()


def test_csv_read_by_pandas_and_pyarrow_equals_arrays_npy_exactly(run_dir, run_cli, tmp_path):
    """Without options: floats read back as the float64 of each recorded value (float32
    widened), integers as their values, NaN as NaN (an empty field: PlotJuggler would take
    a column whose first value is "nan" for text); units in FILE-metadata.json."""
    d, _ = run_dir
    out = tmp_path / "a.csv"
    r = run_cli("export", str(d), "--format", "csv", "--out", str(out))
    assert r.returncode == 0, r.stderr
    arr = load_arrays(d)
    header = out.read_text().splitlines()[0]
    assert header == ",".join(arr.dtype.names)  # plain names: PlotJuggler's header row
    assert "nan" not in out.read_text().lower()
    df = pd.read_csv(out)
    t = pc.read_csv(out)
    for name in arr.dtype.names:
        want = arr[name].astype(np.float64)
        assert same_bits(df[name].to_numpy(dtype=np.float64), want), name
        got = t[name].to_numpy(zero_copy_only=False).astype(np.float64)  # pyarrow: nan null
        assert same_bits(got, want), name
    meta = json.loads((tmp_path / "a.csv-metadata.json").read_text())
    assert meta["url"] == "a.csv"
    cols = {c["name"]: c for c in meta["columns"]}
    assert list(cols) == list(arr.dtype.names)
    assert cols["t"]["unit"] == "s" and cols["est_pitch"]["dtype"] == "float"
    assert meta["metadata"]["hil_bench.summary"] == json.loads((d / "summary.json").read_text())


def test_result_to_parquet_and_to_csv_write_what_the_command_writes(run_dir, run_cli,
                                                                    tmp_path):
    d, res = run_dir
    for fmt in ("parquet", "csv"):
        cli, api = tmp_path / f"cli.{fmt}", tmp_path / f"api.{fmt}"
        assert run_cli("export", str(d), "--format", fmt, "--out", str(cli)).returncode == 0
        assert getattr(res, f"to_{fmt}")(api) == api
        assert api.read_bytes() == cli.read_bytes(), fmt
    assert (tmp_path / "api.csv-metadata.json").read_text().replace("api.csv", "") == (
        tmp_path / "cli.csv-metadata.json").read_text().replace("cli.csv", "")


def test_a_run_without_a_directory_exports_from_memory(tmp_path):
    res = hil_bench.run("paper-delay2", target="sil", duration=0.3, seed=2)
    assert res.dir is None
    t = pq.read_table(res.to_parquet(tmp_path / "m.parquet"))
    assert same_bits(t["pitch"].to_numpy(), res.arrays["pitch"])
    assert t.schema.metadata[b"hil_bench.scenario"] == b"paper-delay2"
    with pytest.raises(hil_bench.UserError, match="exists"):
        res.to_parquet(tmp_path / "m.parquet")
    res.to_parquet(tmp_path / "m.parquet", force=True)


def cut_arrays(d: Path) -> None:
    """arrays.npy cut in its data (as a copy cut short would be)."""
    p = d / ARRAYS_FILE
    p.write_bytes(p.read_bytes()[:-1000])


def cut_header(d: Path) -> None:
    p = d / ARRAYS_FILE
    p.write_bytes(p.read_bytes()[:100])


@pytest.mark.parametrize(("damage", "code", "words"), [
    (cut_arrays, 1, "cut short"), (cut_header, 1, "not a readable recording")])
def test_a_damaged_arrays_file_is_one_line_and_writes_nothing(run_dir, run_cli, tmp_path,
                                                               damage, code, words):
    import shutil

    d = tmp_path / "run"
    shutil.copytree(run_dir[0], d)
    damage(d)
    before = files(d)
    r = run_cli("export", str(d))
    assert r.returncode == code, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and ARRAYS_FILE in lines[0], r.stderr
    assert files(d) == before and r.stdout == ""


def test_refusals_are_one_line_exit_2_and_leave_no_file(run_dir, run_cli, tmp_path):
    d, _ = run_dir
    mine = tmp_path / "mine.parquet"
    mine.write_text("the user's")
    notrun = tmp_path / "notrun"
    notrun.mkdir()
    cases = [
        (("export", str(d), "--out", str(mine)), "exists"),
        (("export", str(notrun)), "not a run directory"),
        (("export", str(tmp_path / "missing")), "not a directory"),
        (("export", str(d), "--format", "xlsx"), "invalid choice"),
        (("export", str(d), "--out", str(tmp_path)), "is a directory"),
    ]
    before = files(tmp_path), files(d)
    for args, words in cases:
        r = run_cli(*args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and words in lines[0], (args, r.stderr)
    assert (files(tmp_path), files(d)) == before
    assert mine.read_text() == "the user's"
    r = run_cli("export", str(d), "--out", str(mine), "--force")
    assert r.returncode == 0, r.stderr
    assert pq.read_table(mine).num_rows == 150


def test_a_csv_whose_metadata_file_exists_is_refused_too(run_dir, run_cli, tmp_path):
    d, _ = run_dir
    (tmp_path / "a.csv-metadata.json").write_text("{}")
    r = run_cli("export", str(d), "--format", "csv", "--out", str(tmp_path / "a.csv"))
    assert r.returncode == 2 and "a.csv-metadata.json: exists" in r.stderr
    assert files(tmp_path) == {"a.csv-metadata.json"}


def test_docs_sweeps_md_pandas_snippet_runs_on_a_real_sweeps_results(root, tmp_path):
    """The snippet of docs/sweeps.md, as written there but for the directory, on the results
    of a real two-point sweep (the Dask local cluster, one worker)."""
    spec = tmp_path / "my-sweep.toml"
    spec.write_text('[sweep]\nscenario = "paper-delay2"\nduration_s = 0.5\nseeds = 1\n\n'
                    "[grid]\ndelay = [0, 2]\n")
    out = tmp_path / "runs" / "sweep-my-sweep"
    r = subprocess.run([sys.executable, "-m", "hil_bench", "sweep", str(spec), "--workers", "1",
                        "--out", str(out)], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    doc = (root / "docs" / "sweeps.md").read_text()
    snippets = [s for s in re.findall(r"```python\n(.*?)```", doc, re.S) if "to_pandas" in s]
    assert len(snippets) == 1
    code = snippets[0]
    assert "runs/sweep-my-sweep/results.parquet" in code
    # a fresh interpreter in the sweep's parent: the snippet's relative path is the sweep's
    check = "\nprint(len(t), sorted(t['delay'].tolist()))"
    r = subprocess.run([sys.executable, "-c", code + check],
                       cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-3:] == ["2", "[0,", "2]"]


def test_ctrl_c_during_an_export_leaves_no_file_under_either_name(tmp_path):
    """SIGINT while the CSV is being written (a recording of 400,000 rows takes seconds):
    exit 130, one line, neither the CSV nor its metadata file, no temporary file."""
    d = tmp_path / "big"
    d.mkdir()
    arr = np.zeros(400_000, DTYPE)
    arr["valid"], arr["t"] = 1, np.arange(len(arr)) * 1e-3
    np.save(d / ARRAYS_FILE, arr)
    proc = subprocess.Popen([sys.executable, "-m", "hil_bench", "export", str(d), "--format",
                             "csv"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: any(p.name.startswith(".arrays.csv.") for p in d.iterdir()),
                 timeout=60, what="the CSV's temporary file", proc=proc)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 130 and err.strip() == "hil-bench: interrupted", err
    assert files(d) == {ARRAYS_FILE}
