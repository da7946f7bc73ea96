"""Software-in-the-loop runs: the Python plant and the host build of the C core, in lockstep."""

from __future__ import annotations

import math
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from hil_bench.config import RunConfig
from hil_bench.core import Core, Params, params_for_run, params_hash
from hil_bench.plant import Plant
from hil_bench.plant.plant import DUTY_FULL_SCALE
from hil_bench.records import ARRAYS_FILE, SUMMARY_FILE, ArrayRecorder, MemoryRecorder, write_json
from hil_bench.scenario_io import write_resolved

NAN = math.nan


def run_sil(run: RunConfig, out_dir: Path | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Run the scenario; return (recorded rows, summary). With ``out_dir``, also write the
    run directory (arrays.npy as the run goes, summary.json and scenario.toml at the end)."""
    steps = run.steps
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        write_resolved(run, out_dir / "scenario.toml")
        rec: ArrayRecorder | MemoryRecorder = ArrayRecorder(out_dir / ARRAYS_FILE, steps)
    else:
        rec = MemoryRecorder(steps)
    plant = Plant(run)
    core = Core(params_for_run(run))
    period = plant.params.period
    try:
        for k in range(steps):
            s = plant.sense()
            y = plant.y
            extra = (plant.motor_torque(), plant.lean_torque(), plant.push_force())
            o = core.step(s)
            dl, dr = o.duty[0], o.duty[1]
            plant.advance(dl, dr)
            al, ar = plant.duty_acting
            rec.write((
                k, k * period, *y, *extra,
                s.gyro, s.acc_x, s.acc_z, s.enc_l, s.enc_r,
                dl, dr, al, ar, o.flags,
                o.pitch, o.pitch_rate, o.speed, o.accel_des, o.tau_mpc, o.h_hat,
                o.tau_cmd, o.i_cmd, o.v_cmd,
                0, NAN, NAN, 0,
            ))  # fmt: skip
    finally:
        rec.flush()
    arr = rec.arr[: rec.rows]
    summary = summarize(arr, run, target="sil", fall_time=plant.fall_time)
    if out_dir is not None:
        arr = np.array(arr)  # a copy, so the memory map can close
        rec.close()
        _write_rrd(arr, out_dir, run.name)
        write_json(out_dir / "firmware.json", _core_info(core, params_for_run(run)))
        summary["recording"] = str(out_dir)
        write_json(out_dir / SUMMARY_FILE, summary)
    return arr, summary


def _write_rrd(arr: np.ndarray, out_dir: Path, name: str) -> None:
    """The rerun recording of a SIL run, in one batch at the end: nothing runs in real
    time here, and the arrays were on disk as the run went."""
    from hil_bench.viz.rerun_log import RerunRecorder

    rr_rec = RerunRecorder(out_dir / "recording.rrd", f"{name}-{out_dir.name}")
    rr_rec.flush(arr, len(arr), final=True)
    rr_rec.close()


def _core_info(core: Core, params: Params) -> dict[str, Any]:
    """What ran as the "firmware" of a SIL run: the host build of the controller core."""
    lib = Path(core.lib._name)
    return {"target": "host", "library": str(lib),
            "build_id": f"0x{zlib.crc32(lib.read_bytes()):08x}",  # of the library's bytes
            "param_hash": f"0x{params_hash(params):08x}"}


def summarize(
    arr: np.ndarray, run: RunConfig, *, target: str, fall_time: float | None
) -> dict[str, Any]:
    """The figures every run reports (keys fixed by the issues; see docs/results.md)."""
    pitch = arr["pitch"]
    duty = np.concatenate([arr["duty_act_l"], arr["duty_act_r"]]).astype(float)
    sc = run.scenario
    return {
        "scenario": run.name,
        "controller": sc.controller.mode,
        "target": target,
        "delay_samples": sc.delay,
        "predict_delay_samples": sc.controller.predict_delay,
        "tdc_delay_samples": run.tdc_delay,
        "seed": sc.seed,
        "rate_hz": run.vehicle.sampling.rate_hz,
        "steps": int(len(arr)),
        "duration_s": float(len(arr) / run.vehicle.sampling.rate_hz),
        "fell": fall_time is not None,
        "fall_time_s": fall_time,
        "max_abs_pitch_deg": _max_abs_deg(pitch),
        "rms_pitch_deg": float(np.degrees(np.sqrt(np.mean(pitch**2)))) if len(arr) else 0.0,
        "max_abs_torque_nm": float(np.max(np.abs(arr["motor_torque"]), initial=0.0)),
        "max_abs_torque_cmd_nm": float(np.max(np.abs(arr["tau_cmd"]), initial=0.0)),
        "max_abs_duty": float(np.max(np.abs(duty), initial=0.0) / DUTY_FULL_SCALE),
        "max_abs_est_error_deg": _max_abs_deg(arr["est_pitch"] - pitch),
        "saturated_steps": int(np.count_nonzero(arr["flags"] & 0x02)),
    }


def _max_abs_deg(v: np.ndarray) -> float:
    return float(np.degrees(np.max(np.abs(v), initial=0.0)))
