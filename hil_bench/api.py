"""The Python API: one function runs one experiment; the run commands are thin wrappers.

    import hil_bench
    res = hil_bench.run("paper-delay2", target="sil", duration=2.0, seed=1)
    res.summary["max_abs_pitch_deg"], res.arrays["pitch"], res.dir

docs/api.md describes every keyword.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil_bench.config import RunConfig, load_run
from hil_bench.errors import RunError, UserError
from hil_bench.expect import failed, line
from hil_bench.firmware import CONTROLLER_KEYS
from hil_bench.firmware import label as firmware_label
from hil_bench.link import FaultConfig
from hil_bench.link.protocol import DEFAULT_BAUD
from hil_bench.params import params_for_run
from hil_bench.plant import Plant
from hil_bench.plant.faults import LINK_BIT
from hil_bench.records import (
    ARRAYS_FILE,
    ArrayRecorder,
    MemoryRecorder,
    Recording,
    write_json,
)
from hil_bench.rundir import (
    SUMMARY_FILE,
    Claimed,
    claim_run_dir,
    discard_run_files,
    reserve_space,
)
from hil_bench.runner import schedule
from hil_bench.runner.endpoints import host_firmware
from hil_bench.runner.loop import LoopResult, run_loop
from hil_bench.runner.pacing import make_pacer
from hil_bench.runner.stop import StopSignals
from hil_bench.runner.summary import outcome, run_figures, timing
from hil_bench.runner.targets import Opened, Target, Wrap, check_target, open_endpoint
from hil_bench.scenario_io import write_resolved


@dataclass
class Result:
    """What a run gives: ``summary`` (the keys of summary.json), ``arrays`` (a numpy
    structured array with the columns of records.COLUMNS, one row per sample) and ``dir``
    (the run directory, or None when nothing was written)."""

    summary: dict[str, Any]
    arrays: np.ndarray
    dir: Path | None

    def assert_ok(self, *, max_pitch_deg: float | None = None) -> Result:
        """Fail (AssertionError) unless the vehicle stayed up, the run completed with no
        deadline miss, every expectation of its scenario held and, if given, max |pitch|
        stayed below ``max_pitch_deg``; the message carries the FAIL lines, the summary's
        figures and the run directory."""
        __tracebackhide__ = True  # pytest shows the test's line, not the bench's frame
        s = self.summary
        problems = [p for p, bad in (
            ("it fell", s["fell"]), ("it did not complete", not s.get("completed", True)),
            (f"{s.get('deadline_misses')} deadline misses", s.get("deadline_misses")),
            (f"max |pitch| {s['max_abs_pitch_deg']:.3f} deg >= {max_pitch_deg}",
             max_pitch_deg is not None and s["max_abs_pitch_deg"] >= max_pitch_deg),
        ) if bad] + [line(r) for r in failed(s.get("expectations"))]
        if problems:
            raise AssertionError(f"{'; '.join(problems)}: {describe(self)}")
        return self

    def to_parquet(self, path: str | Path, *, force: bool = False) -> Path:
        """The arrays as Parquet, units and summary in the schema's metadata, as
        ``hil-bench export --format parquet`` writes them (hil_bench/export.py). An existing
        ``path`` is a UserError unless ``force``."""
        from hil_bench.export import write

        return write(self.arrays, self.summary, path, "parquet", force)

    def to_csv(self, path: str | Path, *, force: bool = False) -> Path:
        """The arrays as CSV, with ``PATH-metadata.json`` (units, summary) beside it, as
        ``hil-bench export --format csv`` writes them."""
        from hil_bench.export import write

        return write(self.arrays, self.summary, path, "csv", force)


def describe(res: Result) -> str:
    """One line of a run's figures and where its directory is."""
    s = res.summary
    keys = ("scenario", "controller", "target", "steps", "fell", "fall_time_s",
            "max_abs_pitch_deg", "max_abs_torque_nm", "deadline_misses", "error")
    fw = firmware_label(s)  # foreign firmware: what ran, not the scenario's controller
    figures = ", ".join(([fw] if fw else []) + [f"{k}={s[k]}" for k in keys
                                                if k in s and not (fw and k == "controller")])
    return f"{figures}; run directory {res.dir}" if res.dir else figures


def run(
    scenario: str = "paper-delay2",
    *,
    target: str = "sil",
    pacing: str | None = None,
    controller: str | None = None,
    delay: int | None = None,
    predict_delay: int | None = None,
    duration: float | None = None,
    seed: int | None = None,
    faults: str | FaultConfig | None = None,
    baud: int = DEFAULT_BAUD,
    out: str | Path | None = None,
    force: bool = False,
    rerun: bool = True,
    live_url: str | None = None,
    status_line: bool = False,
    elf: str | Path | None = None,
    foreign: bool = False,
    events: list[dict[str, Any]] | None = None,
    expect: dict[str, Any] | None = None,
) -> Result:
    """Run ``scenario`` (a name in config/scenarios/ or a TOML path) against ``target``:
    "sil", "vmcu" or a serial port. Bad values raise UserError before any work; a run that
    cannot complete (MCU gone, link dead) raises RunError after writing what it recorded."""
    cfg = load_run(scenario, controller=controller, delay=delay, duration_s=duration,
                   seed=seed, predict_delay=predict_delay, events=events, expect=expect)
    return run_config(cfg, target=target, pacing=pacing, faults=faults, baud=baud, out=out,
                      force=force, rerun=rerun, live_url=live_url, status_line=status_line,
                      elf=elf, foreign=foreign)


def run_config(
    cfg: RunConfig,
    *,
    target: str = "sil",
    pacing: str | None = None,
    faults: str | FaultConfig | None = None,
    baud: int = DEFAULT_BAUD,
    out: str | Path | Claimed | None = None,
    force: bool = False,
    rerun: bool = True,
    live_url: str | None = None,
    status_line: bool = False,
    wrap_transport: Wrap | None = None,
    elf: str | Path | None = None,
    foreign: bool = False,
) -> Result:
    """``run`` of a configuration already resolved (hil_bench.config.load_run).
    ``out`` must not exist (``force``: it may be a finished run's directory, replaced), or
    be a ``rundir.Claimed`` directory made for this run; ``wrap_transport`` puts a
    transport of the caller's around the serial port's; ``elf`` runs that firmware in the
    virtual MCU instead of ours, ``foreign`` says the board at the port runs its own: their
    HELLO is checked for the protocol only (hil_bench.firmware)."""
    if faults is None and target != "sil":
        faults = cfg.faults  # the scenario's [faults]: link faults, for runs with a link
    t = check_target(target, pacing, baud, faults, elf, foreign)
    check_steps(cfg)
    schedule.check(cfg, t.kind, t.pacing)
    run_dir = _claim(out, force)
    with StopSignals():  # for the whole run: a signal during the shutdown only hurries it
        try:
            return _execute(cfg, t, run_dir, rerun, live_url, status_line, wrap_transport)
        except UserError as e:
            if run_dir is not None and not isinstance(e, RunError):
                discard_run_files(run_dir)  # it never started: leave nothing behind
            raise


def run_sample_by_sample(cfg: RunConfig) -> Result:
    """A SIL run in memory through the sample-by-sample loop of HIL runs (runner/loop.py,
    the core in-process) instead of lanes: the reference that tests/test_lanes.py holds
    lanes to, and the per-point engine `hil-bench bench --only lanes` sets beside them."""
    check_steps(cfg)
    t = check_target("sil", "lockstep", DEFAULT_BAUD, None)
    with StopSignals():
        return _execute(cfg, t, None, False, None, False, None, lanes=False)


def _execute(cfg: RunConfig, t: Target, out: Path | None, rerun: bool, live_url: str | None,
             status_line: bool, wrap: Wrap | None, lanes: bool = True) -> Result:
    try:
        reserve = reserve_space(out) if out is not None else None
        recording = _recording(cfg, out, rerun, live_url, stream=t.kind != "sil")
    except UserError:  # a full or read-only disk: the run cannot start; take its files back
        if out is not None:
            discard_run_files(out)
        raise
    ran = _Ran()
    try:
        with contextlib.ExitStack() as stack:
            if lanes and t.kind == "sil" and t.pacing == "lockstep":
                _run_lanes_of_one(cfg, out, recording, status_line, ran)
            else:
                _run_loop(cfg, t, out, recording, status_line, wrap, stack, ran)
            loop, opened = ran.loop, ran.opened
            arr = recording.close()
            loop.error = loop.error or recording.error
            if reserve is not None:
                reserve.unlink()  # room for the summary, should the disk be full
            summary = _summary(cfg, t, arr, ran, out)
            _write_summary(out, summary)  # before a dead virtual MCU's error leaves the block
    finally:
        arr = recording.close()
    if opened is not None and opened.vmcu is not None and opened.vmcu.report is not None:
        summary["vmcu"] = opened.vmcu.report.line  # its exit report, now that it has stopped
        _write_summary(out, summary)
    if loop.error is not None:
        raise loop.error
    return Result(summary, arr, out)


@dataclass
class _Ran:
    """What a run's loop left for its summary."""

    loop: LoopResult = field(default_factory=LoopResult)
    opened: Opened | None = None  # the target's endpoint, if it could be opened
    fall_time: float | None = None
    log: list[dict[str, Any]] = field(default_factory=list)  # the events' log
    extra: dict[str, Any] = field(default_factory=dict)  # the endpoint's figures
    firmware: dict[str, Any] = field(default_factory=dict)  # firmware.json


def _run_lanes_of_one(cfg: RunConfig, out: Path | None, recording: Recording,
                      status_line: bool, ran: _Ran) -> None:
    """A SIL run in lockstep: hil_bench.lanes, a batch of one lane."""
    from hil_bench import lanes

    ran.firmware = host_firmware(params_for_run(cfg))
    if out is not None:
        write_json(out / "firmware.json", ran.firmware)
    one = lanes.run_one(cfg, recording, status_line=status_line)
    ran.loop, ran.fall_time, ran.log = one.loop, one.fall_time, one.log


def _run_loop(cfg: RunConfig, t: Target, out: Path | None, recording: Recording,
              status_line: bool, wrap: Wrap | None, stack: contextlib.ExitStack,
              ran: _Ran) -> None:
    """A run sample by sample (runner/loop.py): against an MCU, or SIL paced to the clock."""
    plant = Plant(cfg)
    try:
        ran.opened = opened = open_endpoint(cfg, t, stack, wrap)
    except RunError as e:  # the MCU did not answer, or said something impossible
        ran.loop.error = e
        return
    ran.firmware = {**opened.endpoint.firmware_info(), **opened.firmware_extra}
    if out is not None:
        write_json(out / "firmware.json", ran.firmware)
    actions, ran.log = schedule.build(cfg, plant, opened.endpoint, t.kind)
    pacer = make_pacer(t.pacing, plant.params.period)
    try:
        ran.loop = run_loop(plant, opened.endpoint, pacer, recording, cfg.steps,
                            status_line=status_line, actions=actions)
    finally:
        ran.extra, late = opened.endpoint.finish(ran.loop.error is None)
        ran.loop.error = ran.loop.error or late
        ran.fall_time = plant.fall_time


def _claim(out: str | Path | Claimed | None, force: bool) -> Path | None:
    if out is None:
        return None
    return out.path if isinstance(out, Claimed) else claim_run_dir(Path(out), force)


def check_steps(cfg: RunConfig) -> None:
    """A run of less than one sample would record nothing."""
    if cfg.steps < 1:
        rate = cfg.vehicle.sampling.rate_hz
        raise UserError(f"--duration {cfg.scenario.duration_s:g}: shorter than one sample "
                        f"({1e3 / rate:g} ms at {rate:g} Hz)")


def _misses(arr: np.ndarray, misses: int) -> dict[str, int]:
    """Deadline misses, but those of samples a link event made the bench lose, which are
    counted apart: a scenario's link loss is there to cause them."""
    lost = int(np.count_nonzero(arr["missed"][(arr["active_faults"] & 1 << LINK_BIT) != 0]))
    return {"deadline_misses": misses - lost, "link_event_misses": lost}


def _write_summary(out: Path | None, summary: dict[str, Any]) -> None:
    if out is not None:
        write_json(out / SUMMARY_FILE, summary)


def _recording(cfg: RunConfig, out: Path | None, rerun: bool, live_url: str | None,
               stream: bool) -> Recording:
    """The run directory's files (or memory only when ``out`` is None)."""
    if out is None:
        return Recording(MemoryRecorder(cfg.steps))
    write_resolved(cfg, out / "scenario.toml")
    arrays = ArrayRecorder(out / ARRAYS_FILE)
    rr = None
    if rerun:
        from hil_bench.viz.rerun_log import RerunRecorder

        rr = RerunRecorder(out / "recording.rrd", f"{cfg.name}-{out.name}", live_url)
    return Recording(arrays, rr, stream=stream)


def _summary(cfg: RunConfig, t: Target, arr: np.ndarray, ran: _Ran,
             out: Path | None) -> dict[str, Any]:
    loop, opened, extra, firmware = ran.loop, ran.opened, ran.extra, ran.firmware
    s = run_figures(arr, cfg, target=t.kind, fall_time=ran.fall_time, log=ran.log,
                    link_events=extra.pop("link_events", None))
    if t.firmware.foreign:
        s.update(dict.fromkeys(CONTROLLER_KEYS))  # its controller is its own: firmware says
    late = extra.pop("late_replies", None)
    if t.kind != "sil":
        port = opened.endpoint.port if opened is not None else t.port
        s.update({"pacing": t.pacing, "baud": t.baud, "port": port,
                  "wall_s": loop.wall_s, "cpu_s": loop.cpu_s,
                  "logging_share": loop.log_s / loop.wall_s if loop.wall_s > 0 else None,
                  "skipped_periods": loop.skipped,
                  "host_stages_us": loop.stages.summary() if loop.stages else None,
                  **_misses(arr, loop.misses), **extra,
                  **timing(arr, baud=t.baud, f_cpu=firmware.get("f_cpu"),
                           period_s=1.0 / cfg.vehicle.sampling.rate_hz, late=late),
                  "firmware": firmware or None})
    if out is not None:
        s["recording"] = str(out)
    return outcome(s, cfg, completed=loop.completed and loop.error is None,
                   stopped_by=loop.stopped_by,
                   error=None if loop.error is None else str(loop.error))
