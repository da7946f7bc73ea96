"""One notion of firmware under test (hil_bench.firmware): ours or foreign, through every
path (run --elf / --port --foreign, the API, a sweep spec's elf, push-limit --elf, pytest
--hil-elf), what its HELLO is checked for, and the mistakes the bench refuses (a virtual
MCU in the other pacing). Our own firmware's ELF stands for a foreign one: real simavr."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import hil_bench
from hil_bench.api import describe
from hil_bench.config import load_run
from hil_bench.errors import UserError
from hil_bench.params import params_for_run, params_hash
from hil_bench.runner.targets import firmware_for
from hil_bench.vmcu import VirtualMCU

LABEL = "mode 2 (foreign)"  # our paper-delay2 firmware runs mpc+tdc: HIL_MODE 2


@pytest.fixture(scope="module")
def our_elf() -> Path:
    """Our firmware for paper-delay2 (and push: the same parameters), as a team's ELF."""
    return firmware_for(load_run("paper-delay2"), 500_000)


def cli(*args: str, cwd: Path | None = None, timeout: float = 600
        ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil_bench", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd)


def test_run_elf_runs_a_foreign_firmware_and_says_so(tmp_path, our_elf):
    out, js = tmp_path / "run", tmp_path / "s.json"
    res = cli("run", "--elf", str(our_elf), "--mode", "lockstep", "--duration", "1",
              "--controller", "mpc", "--out", str(out), "--quiet", "--json", str(js))
    assert res.returncode == 0, res.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["firmware"]["kind"] == "foreign" and s["firmware"]["file"] == str(our_elf)
    assert s["firmware"]["mode"] == 2  # HELLO's, though the scenario says --controller mpc
    assert s["controller"] is None  # never the scenario's controller for foreign firmware
    assert json.loads(js.read_text())["firmware"] == s["firmware"]
    head = res.stdout.splitlines()[0]
    assert f"[firmware: {our_elf}, {LABEL}, d=2, vmcu]" in head
    assert "mpc" not in head.replace(str(our_elf), "")
    assert json.loads((out / "firmware.json").read_text())["kind"] == "foreign"


@pytest.mark.parametrize("what, args, expect", [
    ("missing", ["--elf", "{tmp}/nope.elf"], "--elf {tmp}/nope.elf: file not found"),
    ("not an ELF", ["--elf", "{tmp}/fw.hex"],
     "--elf {tmp}/fw.hex: not an ELF file (give the firmware's .elf, not its .hex or .bin)"),
    ("a directory", ["--elf", "{tmp}"], "--elf {tmp}: a directory, not an ELF file"),
    ("on a board", ["--elf", "{elf}", "--port", "{tmp}/fw.hex"],
     "--elf {elf}: a firmware ELF runs in the virtual MCU, not on {tmp}/fw.hex: for a board "
     "running its own firmware give --port DEV --foreign"),
    ("foreign without a port", ["--foreign"], "--foreign: names a board running its own "
     "firmware, with --port DEV (for the virtual MCU give --elf FILE)"),
])
def test_a_bad_firmware_option_is_one_line_before_any_work(tmp_path, our_elf, what, args,
                                                           expect):
    (tmp_path / "fw.hex").write_text(":00000001FF\n")
    subst = {"tmp": str(tmp_path), "elf": str(our_elf)}
    out = tmp_path / "run"
    res = cli("run", *[a.format(**subst) for a in args], "--out", str(out), timeout=120)
    assert res.returncode == 2, what
    assert res.stderr.strip() == f"hil-bench: error: {expect.format(**subst)}"
    assert not out.exists()


def test_the_api_goes_through_the_same_notion(tmp_path, our_elf):
    res = hil_bench.run("paper-delay2", target="vmcu", pacing="lockstep", duration=0.3,
                        elf=our_elf, out=tmp_path / "foreign", rerun=False)
    fw = res.summary["firmware"]
    assert (fw["kind"], fw["file"], fw["mode"]) == ("foreign", str(our_elf), 2)
    line = describe(res)
    assert line.startswith(f"firmware: {our_elf}, {LABEL}") and "controller=" not in line
    ours = hil_bench.run("paper-delay2", target="vmcu", pacing="lockstep", duration=0.3,
                         rerun=False)
    assert ours.summary["firmware"]["kind"] == "ours"
    assert ours.summary["controller"] == "mpc+tdc" and "controller=mpc+tdc" in describe(ours)
    with pytest.raises(UserError, match="--elf .*not an ELF file"):
        hil_bench.run("paper-delay2", target="vmcu", elf=Path(__file__))


def test_our_firmware_on_a_port_is_checked_and_the_errors_say_what_to_do(tmp_path, our_elf):
    """Ours (the default on a port): the controller mode first, naming --controller, then
    the parameter hash, saying how to get matching firmware; --foreign runs it as it is."""
    with VirtualMCU(our_elf, pacing="lockstep") as mcu:
        kw = {"target": mcu.port, "pacing": "lockstep", "duration": 0.3, "rerun": False}
        with pytest.raises(UserError) as e:
            hil_bench.run("paper-delay2", controller="mpc", out=tmp_path / "a", **kw)
        assert str(e.value) == (
            "firmware controller mode 2 (mpc+tdc), the run's is 1 (mpc): give --controller "
            "mpc+tdc to run this firmware, or flash firmware built for mpc (or --foreign to "
            "run it with its own parameters)")
        ours = f"0x{params_hash(params_for_run(load_run('paper-delay2'))):08x}"  # the ELF's
        with pytest.raises(UserError, match=rf"parameter hash {ours} differs from the "
                           r"run's 0x[0-9a-f]{8}: .*make -C firmware avr SCENARIO=.* --foreign"):
            hil_bench.run("paper-delay2", delay=3, out=tmp_path / "b", **kw)
        assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
        res = hil_bench.run("paper-delay2", controller="mpc", foreign=True,
                            out=tmp_path / "c", **kw)
    fw = res.summary["firmware"]
    assert (fw["kind"], fw["port"], fw["mode"]) == ("foreign", mcu.port, 2)
    assert res.summary["steps"] == 30 and res.summary["completed"]


@pytest.mark.parametrize("mcu_mode, run_pacing", [("lockstep", "realtime"),
                                                  ("realtime", "lockstep")])
def test_a_virtual_mcu_in_the_other_pacing_is_refused(tmp_path, our_elf, mcu_mode,
                                                      run_pacing):
    with VirtualMCU(our_elf, pacing=mcu_mode) as mcu:
        with pytest.raises(UserError) as e:
            hil_bench.run("paper-delay2", target=mcu.port, pacing=run_pacing, duration=0.3,
                          rerun=False, out=tmp_path / "run")
        assert str(e.value).startswith(f"{mcu.port}: the virtual MCU there runs in {mcu_mode},"
                                       f" the run's pacing is {run_pacing}")
        assert not (tmp_path / "run").exists()
        if mcu_mode == "lockstep":  # the case through the CLI: one line, exit 2
            res = cli("run", "--port", mcu.port, "--mode", "realtime", "--duration", "0.3",
                      "--out", str(tmp_path / "cli"), timeout=120)
            assert res.returncode == 2 and not (tmp_path / "cli").exists()
            assert res.stderr.strip().splitlines() == [f"hil-bench: error: {e.value}"]
            # the same MCU in its own pacing runs
            ok = hil_bench.run("paper-delay2", target=mcu.port, pacing="lockstep",
                               duration=0.3, rerun=False)
            assert ok.summary["completed"]


def test_the_estimate_error_ignores_missed_rows(our_elf):
    """A real-time run whose link drops frames misses deadlines; the missed rows have no
    estimate, and max_abs_est_error_deg is over the answered ones (it was NaN)."""
    res = hil_bench.run("paper-delay2", target="vmcu", duration=1.0, rerun=False,
                        faults="drop=0.05,seed=1")
    s = res.summary
    assert s["deadline_misses"] > 0
    assert np.isnan(res.arrays["est_pitch"][res.arrays["missed"] == 1]).all()
    err = s["max_abs_est_error_deg"]
    assert np.isfinite(err) and 0 < err < 5
    answered = res.arrays[res.arrays["missed"] == 0]
    assert err == pytest.approx(np.degrees(np.max(np.abs(answered["est_pitch"]
                                                        - answered["pitch"]))))


def _spec(tmp_path: Path, elf_line: str, target: str = "") -> Path:
    d = tmp_path / "specs"
    d.mkdir(exist_ok=True)
    spec = d / "foreign.toml"
    spec.write_text(f'[sweep]\nscenario = "push"\nduration_s = 0.5\nseeds = 1\n{elf_line}\n'
                    f'{target}\n[grid]\n"push.force_n" = [0.0, 100.0]\n')
    return spec


def test_a_sweep_spec_runs_a_foreign_elf_relative_to_the_spec(tmp_path, our_elf):
    fw = tmp_path / "specs" / "fw"
    fw.mkdir(parents=True)
    shutil.copy(our_elf, fw / "team.elf")
    spec = _spec(tmp_path, 'elf = "fw/team.elf"')
    out = tmp_path / "out"
    res = cli("sweep", str(spec), "--out", str(out), "--workers", "1", cwd=Path("/"))
    assert res.returncode == 0, res.stderr
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert len(rows) == 2 and not any(r["error"] for r in rows)
    assert {r["firmware.kind"] for r in rows} == {"foreign"}
    assert {r["firmware.mode"] for r in rows} == {2}
    assert {r["target"] for r in rows} == {"vmcu"} and {r["controller"] for r in rows} == {None}
    assert json.loads((out / "summary.json").read_text())["elf"] == str(fw / "team.elf")


@pytest.mark.parametrize("elf_line, target, expect", [
    ('elf = "fw/none.elf"', "", "key 'sweep.elf' = {d}/fw/none.elf: file not found"),
    ('elf = "foreign.toml"', "", "key 'sweep.elf' = {d}/foreign.toml: not an ELF file"),
    ('elf = 3', "", "key 'sweep.elf' must be the path of a firmware ELF"),
    ('elf = "{elf}"', 'target = "sil"', "key 'sweep.elf': a firmware ELF runs in the "
     "virtual MCU: sweep.target must be \"vmcu\", not 'sil'"),
])
def test_a_bad_sweep_elf_is_one_line_before_any_work(tmp_path, our_elf, elf_line, target,
                                                     expect):
    spec = _spec(tmp_path, elf_line.format(elf=our_elf), target)
    out = tmp_path / "out"
    res = cli("sweep", str(spec), "--out", str(out), "--workers", "1", timeout=120)
    assert res.returncode == 2
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and f"{spec}: " in err
    assert expect.format(d=spec.parent) in err and not out.exists()


def test_push_limit_elf_bisects_the_foreign_firmware(tmp_path, our_elf):
    js = tmp_path / "pl.json"
    res = cli("push-limit", "--elf", str(our_elf), "--duration", "1.5", "--seeds", "1",
              "--tol", "1000", "--workers", "1", "--json", str(js))
    assert res.returncode == 0, res.stderr
    first = res.stdout.splitlines()[0]
    assert first.startswith(f"push-limit: firmware: {our_elf}, {LABEL}, d = 2: survives ")
    r = json.loads(js.read_text())
    assert r["firmware"] == {"kind": "foreign", "file": str(our_elf), "mode": 2}
    assert r["controller"] is None and r["falls_at_ns"] > r["impulse_ns"] >= 50
    assert "1 of 1 seeds stayed up" in res.stderr  # one line per impulse tried
    bad = cli("push-limit", "--elf", str(tmp_path / "no.elf"), timeout=120)
    assert bad.returncode == 2 and bad.stderr.strip() == (
        f"hil-bench: error: --elf {tmp_path / 'no.elf'}: file not found")


def test_pytest_hil_elf_reports_the_foreign_firmware_not_the_scenario_s_controller(
        tmp_path, our_elf):
    """--hil-elf goes through the same notion: no mode check (the scenario says mpc, the
    firmware runs mpc+tdc) and the report names the firmware."""
    project = tmp_path / "team"
    project.mkdir()
    (project / "test_team.py").write_text(
        "def test_runs(hil_run):\n"
        "    res = hil_run('paper-delay2', controller='mpc', duration=0.3)\n"
        "    assert res.summary['firmware']['kind'] == 'foreign'\n"
        "    assert False, 'to see the report'\n")
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          "--hil-elf", str(our_elf)], cwd=project, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "to see the report" in res.stdout and "hil-bench runs" in res.stdout
    section = res.stdout.split("hil-bench runs", 1)[1]
    assert f"firmware: {our_elf}, {LABEL}" in section
    assert "controller=" not in section


def test_a_sweep_point_s_id_covers_the_elf_s_bytes(tmp_path, our_elf):
    """Resume must not take a rebuilt ELF's points for done: its bytes are in the id."""
    from hil_bench.sweep.spec import load_spec, points

    fw = tmp_path / "specs" / "fw"
    fw.mkdir(parents=True)
    shutil.copy(our_elf, fw / "team.elf")
    spec = load_spec(_spec(tmp_path, 'elf = "fw/team.elf"'))
    first = [p.point_id for p in points(spec)]
    assert first == [p.point_id for p in points(spec)] and len(set(first)) == 2
    with (fw / "team.elf").open("ab") as f:
        f.write(b"\0")  # rebuilt
    assert not set(first) & {p.point_id for p in points(spec)}
    ours = load_spec(_spec(tmp_path, "", 'target = "vmcu"'))
    assert not set(first) & {p.point_id for p in points(ours)}
