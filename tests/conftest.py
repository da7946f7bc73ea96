"""Fixtures shared by the tests: the project root, the CLI runner, the test firmware."""

import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from hil_bench.build import board_args

_ROOT = Path(__file__).resolve().parent.parent


# The hardware marker and --hil-port come from hil-bench's own pytest plugin
# (hil_bench/pytest_plugin.py), which these tests use as any firmware team's would.


@pytest.fixture(scope="session")
def root() -> Path:
    """The project root (the directory holding hil_bench/, firmware/, sim/)."""
    return _ROOT


@pytest.fixture(scope="session")
def run_cli() -> Callable[..., subprocess.CompletedProcess[str]]:
    """A function that runs ``python -m hil_bench ARGS`` as a user would."""

    def run(*args: str, env: dict[str, str] | None = None, timeout: float = 120):
        """Run ``python -m hil_bench ARGS``; returns CompletedProcess."""
        return subprocess.run(
            [sys.executable, "-m", "hil_bench", *args],
            capture_output=True,
            text=True,
            cwd=_ROOT,
            env={**os.environ, **(env or {})},
            timeout=timeout,
        )

    return run


@pytest.fixture(scope="session")
def testfw() -> Path:
    """sim/build/testfw: hil-vmcu and the test firmware (sim/testfw/), built once a session;
    skips when the toolchain is missing."""
    for tool in ("make", "cc", "avr-gcc", "avr-objcopy"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not installed")
    r = subprocess.run(
        ["make", "-C", str(_ROOT / "sim"), "-s", "all", "testfw", *board_args()],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr + r.stdout
    return _ROOT / "sim" / "build" / "testfw"


@pytest.fixture(scope="session")
def foreign_elf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A foreign firmware's ELF (firmware/examples/pd_fw.c: a PD balancer of our own that
    shares no code with firmware/core), built once a session at the default baud; skips
    without avr-gcc."""
    from hil_bench.pd_example import build

    if shutil.which("avr-gcc") is None:
        pytest.skip("avr-gcc not installed")
    return build(tmp_path_factory.mktemp("foreign_fw"))
