"""hil-bench push-limit: the bisection on a real small case (SIL runs on a real Dask
cluster), checked against single runs at the limit found and just past it."""

import json

from hil_bench.api import run_config
from hil_bench.config import apply_values, load_run
from hil_bench.sweep.pushlimit import PULSE_S


def pushed(impulse_ns: float) -> dict:
    cfg = load_run("push", controller="mpc", delay=2, duration_s=3.0, seed=1)
    cfg = apply_values(cfg, {"push.force_n": impulse_ns / PULSE_S,
                             "push.duration_s": PULSE_S}, "test")
    return run_config(cfg).summary


def test_the_limit_found_stands_and_just_past_it_falls(tmp_path, run_cli):
    out = tmp_path / "limit.json"
    r = run_cli("push-limit", "--controller", "mpc", "--delay", "2", "--duration", "3",
                "--seeds", "1", "--tol", "5", "--workers", "1", "--json", str(out),
                timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert {"controller", "delay", "impulse_ns", "runs"} <= set(res)
    assert (res["controller"], res["delay"], res["seeds"]) == ("mpc", 2, [1])
    lo, hi = res["impulse_ns"], res["falls_at_ns"]
    assert 0 < hi - lo <= 5.0 and res["runs"] >= 3
    assert not pushed(lo)["fell"] and pushed(hi)["fell"]
    assert f"survives {lo:.2f} N s" in r.stdout


def test_bad_options_are_one_line_errors(run_cli):
    for args, message in ((["--seeds", "0"], "--seeds 0: must be at least 1"),
                          (["--tol", "0"], "--tol 0: must be > 0 N s"),
                          (["--controller", "lqr"], "invalid choice: 'lqr'")):
        r = run_cli("push-limit", "--duration", "1", "--workers", "1", *args)
        assert r.returncode == 2 and message in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
