import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--port", default=None, help="serial port of a real board (hardware tests)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--port"):
        return
    skip = pytest.mark.skip(reason="needs a real board: give its port with --port")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


def run_cli(*args: str, env: dict[str, str] | None = None, timeout: float = 120):
    """Run ``python -m hil_bench ARGS`` as a user would; returns CompletedProcess."""
    return subprocess.run(
        [sys.executable, "-m", "hil_bench", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        timeout=timeout,
    )
