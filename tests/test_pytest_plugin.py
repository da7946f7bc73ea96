"""hil-bench's pytest plugin, used from outside the project as a firmware team would: the
example test file of docs/testing.md in a temporary project, run by pytest in a subprocess."""

from __future__ import annotations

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
