"""hil-vmcu's contract with hil_bench/vmcu.py (docs/vmcu.md): its exit codes and its time
modes, one table each in sim/vmcu.h that the Python side must match, and its JSON status
lines (ready, report, error), read from the real program."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

from hil_bench import vmcu
from hil_bench.build import build_sim
from hil_bench.paths import SIM_DIR
from hil_bench.runner.pacing import PACINGS

VMCU_H = SIM_DIR / "vmcu.h"


def _table(macro: str) -> list[tuple[str, str]]:
    """The X(...) rows of ``#define macro(X)`` in vmcu.h: (first argument, second)."""
    text = VMCU_H.read_text()
    m = re.search(rf"#define {macro}\(X\)((?:[^\n]*\\\n)*[^\n]*)", text)
    assert m, f"no #define {macro}(X) in {VMCU_H}"
    rows = re.findall(r"X\(\s*(\w+)\s*,\s*(\"[^\"]*\"|\d+)", m.group(1))
    assert rows, f"{macro} has no rows"
    return rows


def test_exit_codes_are_vmcu_h_table() -> None:
    c_table = {name: int(status) for name, status in _table("VMCU_EXITS")}
    assert c_table == vmcu.EXIT_CODES


def test_time_modes_are_the_pacings_in_order() -> None:
    modes = tuple(arg.strip('"') for _, arg in _table("VMCU_MODES"))
    assert modes == PACINGS


def _run(*args: str) -> tuple[int, list[dict[str, object]], str]:
    """hil-vmcu ARGS with its status lines on a pipe: (exit code, the lines, stderr)."""
    binary = build_sim()
    r, w = os.pipe()
    try:
        proc = subprocess.run(
            [str(binary), "--status-fd", str(w), *args],
            pass_fds=(w,),
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
    finally:
        os.close(w)
    with os.fdopen(r) as f:
        lines = [json.loads(line) for line in f]
    return proc.returncode, lines, proc.stderr


def test_status_lines_of_a_run_ready_then_report(testfw: Path, tmp_path: Path) -> None:
    """--cycles: one ready line (the port, the link, the clock, the mode, the baud), then the
    report when it stops, exit STOPPED; stderr keeps its lines for people."""
    link = tmp_path / "tty"
    code, lines, err = _run(
        "--elf",
        str(testfw / "echo.elf"),
        "--link",
        str(link),
        "--mode",
        "realtime",
        "--baud",
        "250000",
        "--baud-tolerance",
        "2",
        "--cycles",
        "160000",
    )
    assert code == vmcu.EXIT_STOPPED, err
    # a loaded machine may hold the emulator back: its lag lines may come between the two
    lags = [e for e in lines if e["event"] == "lag"]
    assert all(e["max_ms"] > 0 for e in lags), lags
    lines = [e for e in lines if e["event"] != "lag"]
    assert [e["event"] for e in lines] == ["ready", "report"], lines
    ready, report = lines
    assert str(ready["port"]).startswith("/dev/pts/") and ready["link"] == str(link)
    assert ready["clock_hz"] == 16_000_000 and ready["mcu"] == "atmega328p"
    assert ready["mode"] == "realtime" and ready["baud"] == 250000 and ready["gdb"] is None
    rep = vmcu.VmcuReport.from_event(report)
    assert rep.cycles >= 160000 and rep.emulated_s == pytest.approx(0.01, rel=0.01)
    assert f"hil-vmcu: {rep.line}" in err and not link.exists()


@pytest.mark.parametrize(
    ("args", "name", "match"),
    [
        (["--mode", "fast"], "USAGE", "bad --mode 'fast' (realtime or lockstep)"),
        (["--elf", "/nonexistent.elf"], "USAGE", "ELF not found: /nonexistent.elf"),
    ],
)
def test_status_line_of_an_error(testfw: Path, args: list[str], name: str, match: str) -> None:
    """A failure: one error line with the exit code, its name in vmcu.h's table and the
    message that stderr's last line gives people."""
    code, lines, err = _run(*args)
    assert code == vmcu.EXIT_CODES[name], err
    assert lines == [{"event": "error", "code": code, "name": name, "message": match}]
    assert err.strip().splitlines()[-1] == f"hil-vmcu: error: {match}"


def test_crash_is_an_error_line_after_the_report(testfw: Path) -> None:
    code, lines, _ = _run("--elf", str(testfw / "crash.elf"))
    assert code == vmcu.EXIT_CODES["CRASHED"]
    assert [e["event"] for e in lines] == ["ready", "report", "error"], lines
    error = lines[-1]
    assert error["name"] == "CRASHED" and "jumped into erased flash" in str(error["message"])
