"""hil-bench's pytest plugin, used from outside the project as a firmware team would: the
example test file of docs/testing.md in a temporary project, run by pytest in a subprocess."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest


def team_project(tmp_path: Path, root: Path, extra: str = "") -> Path:
    project = tmp_path / "team"
    project.mkdir()
    shutil.copy(root / "docs" / "examples" / "test_firmware_team.py", project)
    if extra:
        (project / "test_extra.py").write_text(extra)
    return project


def pytest_in(project: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           *args], cwd=project, capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("target", ["sil", "vmcu"])
def test_the_example_passes_on_each_target(tmp_path, root, target):
    project = team_project(tmp_path, root)
    res = pytest_in(project, "--hil-target", target, "--junitxml", str(tmp_path / "j.xml"))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "7 passed, 1 skipped" in res.stdout  # the hardware test needs --hil-port
    assert 'tests="8"' in (tmp_path / "j.xml").read_text()


def test_a_failing_run_reports_its_summary_and_directory(tmp_path, root):
    failing = ('def test_too_strict(hil_run):\n'
               '    hil_run("push", duration=2.0).assert_ok(max_pitch_deg=0.01)\n')
    project = team_project(tmp_path, root, failing)
    res = pytest_in(project, "--hil-target", "sil", "test_extra.py")
    assert res.returncode == 1
    out = res.stdout
    assert "max |pitch|" in out and ">= 0.01" in out
    assert "hil-bench runs" in out and "run directory" in out and "scenario=push" in out


@pytest.mark.parametrize("args, message", [
    (["--hil-elf", "missing.elf"], "--hil-elf missing.elf: file not found"),
    (["--hil-elf", "."], "--hil-elf .: a directory, not an ELF file"),
    (["--hil-elf", "test_firmware_team.py"], "--hil-elf test_firmware_team.py: not an ELF "
                                             "file"),
    (["--hil-target", "nonsense"], "--hil-target nonsense: serial port nonsense does not "
                                   "exist (give sil, vmcu or a serial port)"),
    (["--hil-baud", "0"], "--hil-baud 0: must be a positive number of bits per second"),
    (["--hil-baud", "300000"], "--hil-baud 300000: the atmega328p's USART at 16 MHz cannot "
                               "make it"),
])
def test_a_bad_option_stops_the_session_with_one_usage_error(tmp_path, root, args, message):
    res = pytest_in(team_project(tmp_path, root), *args)
    out = res.stdout + res.stderr
    assert res.returncode == pytest.ExitCode.USAGE_ERROR, out
    assert out.count(message) == 1, out
    assert "ERROR" not in out.replace(f"ERROR: {message}", ""), out  # no ERROR per test
    assert "passed" not in out and "Traceback" not in out, out


def test_a_failing_expectation_shows_plain_numbers_and_no_bench_frames(tmp_path, root):
    failing = ('PUSH = [{"t": 0.2, "push": {"force_n": 1000.0, "duration_s": 0.1}}]\n'
               'def test_slow_recovery(hil_run):\n'
               '    res = hil_run("paper-delay2", duration=2.0, events=PUSH,\n'
               '                  expect={"recovered_within_s": {"le": 0.01}})\n'
               '    assert res.summary["recovered_within_s"] < 0.01, res.summary["expectations"]\n'
               'def test_assert_ok(hil_run):\n'
               '    hil_run("paper-delay2", duration=2.0, events=PUSH,\n'
               '            expect={"recovered_within_s": {"le": 0.01}}).assert_ok()\n')
    project = team_project(tmp_path, root, failing)
    res = pytest_in(project, "--hil-target", "sil", "test_extra.py")
    out = res.stdout
    assert res.returncode == 1 and "2 failed" in out, out
    assert "np.float64" not in out, out
    # the run's recovery time, the same plain number in each of the three places
    got = re.search(r"'measured': (\d+\.\d+)", out)
    assert got, out
    x = got.group(1)
    assert f"assert {x} < 0.01" in out, out
    assert f"FAIL recovered_within_s = {x} (want <= 0.01)" in out, out
    # assert_ok's frame is hidden: the traceback ends at the test's own line
    assert "hil_bench/api.py" not in out and "def assert_ok" not in out, out


def test_the_firmware_under_test_comes_from_hil_elf_and_runs_under_xdist(tmp_path, root):
    from hil_bench.config import load_run
    from hil_bench.runner.targets import firmware_for

    elf = firmware_for(load_run("paper-delay2"), 500_000)  # ours, as a team's ELF
    project = team_project(tmp_path, root)
    res = pytest_in(project, "--hil-elf", str(elf), "-n", "2",
                    "-k", "each_scenario or hello")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "3 passed" in res.stdout


@pytest.mark.hil_scenario("push", duration=2.0)
def test_this_suite_uses_the_plugin_too(hil_run, hil_vmcu):
    """Dogfood: the plugin's fixtures in the project's own suite (vmcu, lockstep)."""
    from hil_bench.link import HelloRequest, MsgType

    res = hil_run().assert_ok(max_pitch_deg=5.0)
    assert res.summary["target"] == "vmcu" and res.dir is not None and res.dir.exists()
    hil_vmcu.link.send(HelloRequest())
    assert hil_vmcu.link.expect(MsgType.HELLO, version=1).mode == 2
