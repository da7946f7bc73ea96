"""Against a real board flashed with the firmware: skipped unless --hil-port is given.

    .venv/bin/python -m pytest tests/test_hardware.py --hil-port /dev/ttyACM0
"""

import json

import pytest

pytestmark = pytest.mark.hardware


def test_realtime_run_against_the_board(request, tmp_path, run_cli):
    port = request.config.getoption("--hil-port")
    js = tmp_path / "s.json"
    res = run_cli("run", "--port", port, "--duration", "5", "--quiet", "--out",
                  str(tmp_path / "run"), "--json", str(js), timeout=120)
    assert res.returncode == 0, res.stderr
    s = json.loads(js.read_text())
    assert s["target"] == "serial" and s["completed"] and s["steps"] == 500
    assert s["crc_errors"] == 0
    print(f"\nboard: {s['deadline_misses']} misses, RTT p50 {s['rtt_ms']['p50']:.2f} ms "
          f"(floor {s['rtt_limit_ms']:.2f} ms), control step {s['fw_cycles']['p50']:.0f} cycles")
