"""A run's summary: the figures every run reports (summary.json; docs/results.md and the
README's "What the numbers mean" say what they mean), and those only a HIL run has."""

from __future__ import annotations

from typing import Any

import numpy as np

from hil_bench.config import RunConfig
from hil_bench.link.protocol import DUTY_FULL_SCALE, Flag, MsgType, wire_len, wire_time_s


def summarize(arr: np.ndarray, run: RunConfig, *, target: str,
              fall_time: float | None) -> dict[str, Any]:
    """The plant's and the controller's figures, from the recorded rows."""
    pitch = arr["pitch"]
    duty = np.concatenate([arr["duty_act_l"], arr["duty_act_r"]]).astype(float)
    sc = run.scenario
    return {
        "scenario": run.name,
        "controller": sc.controller.mode,
        "target": target,
        "delay_samples": sc.delay,
        "predict_delay_samples": run.predict_delay,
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
        # of the samples the firmware answered: a missed one has no estimate (NaN)
        "max_abs_est_error_deg": _max_abs_deg((arr["est_pitch"] - pitch)[arr["missed"] == 0]),
        "saturated_steps": int(np.count_nonzero(arr["flags"] & Flag.SATURATED)),
    }


def timing(arr: np.ndarray, *, baud: int, f_cpu: int | None) -> dict[str, Any]:
    """A HIL run's timing: round trips against their physical floor, lateness, the MCU's
    control step (over the samples it answered)."""
    cycles = arr["fw_cycles"][arr["missed"] == 0].astype(float)
    med_cycles = float(np.median(cycles)) if len(cycles) else 0.0
    return {
        "rtt_ms": percentiles(arr["rtt_ms"].astype(float)),
        "rtt_limit_ms": rtt_limit_ms(baud, med_cycles, f_cpu) if f_cpu else None,
        "lateness_us": percentiles(arr["lateness_us"].astype(float)),
        "fw_cycles": {"p50": med_cycles, "max": float(cycles.max()) if len(cycles) else 0.0},
    }


def rtt_limit_ms(baud: int, fw_cycles: float, f_cpu: int) -> float:
    """The physical floor of a round trip: SENSOR and ACTUATE on the wire plus the step."""
    wire = wire_time_s(wire_len(MsgType.SENSOR) + wire_len(MsgType.ACTUATE), baud)
    return 1e3 * (wire + fw_cycles / f_cpu)


def percentiles(v: np.ndarray) -> dict[str, float | None]:
    """p50, p99 and max of the finite values (None when there are none)."""
    v = v[np.isfinite(v)]
    if not len(v):
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def _max_abs_deg(v: np.ndarray) -> float:
    return float(np.degrees(np.max(np.abs(v), initial=0.0)))


RECOVERED_DEG = 1.0  # recovered: within this of the final mean pitch, to the end
FINAL_WINDOW_S = 1.0  # the final mean pitch: over the run's last second


def event_figures(arr: np.ndarray, rate_hz: float, log: list[dict[str, Any]],
                  link_events: list[dict[str, Any]] | None,
                  fall_time: float | None) -> dict[str, Any]:
    """The events' log and the figures about them that [expect] may name: the worst time
    to the MCU's failsafe after a link event (HIL), the recovery after the last event."""
    out: dict[str, Any] = {"events": log}
    if link_events is not None:
        for e in link_events:
            log[e["index"]]["failsafe_ms"] = e["failsafe_ms"]
        times = [e["failsafe_ms"] for e in link_events]
        out["failsafe_within_ms"] = None if None in times or not times else max(times)
        if not times:
            out["failsafe_within_ms_why"] = "no link event fired"
        elif None in times:
            i = link_events[times.index(None)]["index"]
            out["failsafe_within_ms_why"] = f"the MCU's failsafe did not engage during events[{i}]"
    fired = [e for e in log if e["fired"] and not e["skipped"]]
    if fired:
        last = fired[-1]
        end = last["end_sample"] if last["end_sample"] is not None else last["sample"]
        out["recovered_within_s"], why = _recovery(arr["pitch"], end, rate_hz)
        if fall_time is not None:
            out["recovered_within_s"], why = None, f"it fell at {fall_time:.2f} s"
        if why:
            out["recovered_within_s_why"] = why
    return out


def _recovery(pitch: np.ndarray, end: int, rate_hz: float) -> tuple[float | None, str | None]:
    """Seconds from sample ``end`` until pitch stays within RECOVERED_DEG of its final mean."""
    n = len(pitch)
    if end >= n:
        return None, "the last event ends with the run"
    final = np.degrees(pitch[max(end, n - int(FINAL_WINDOW_S * rate_hz)):])
    off = np.abs(np.degrees(pitch[end:]) - final.mean()) >= RECOVERED_DEG
    if off[-1]:
        return None, f"not back within {RECOVERED_DEG:g} deg of its final mean pitch by the end"
    last_off = np.flatnonzero(off)
    return (0.0 if not len(last_off) else int(last_off[-1] + 1) / rate_hz), None  # not np.float64
