"""A run's summary: the figures every run reports (summary.json; docs/results.md and the
README's "What the numbers mean" say what they mean), and those only a HIL run has."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hil_bench.config import RunConfig
from hil_bench.expect import evaluate, failed
from hil_bench.link.protocol import DUTY_FULL_SCALE, Flag, MsgType, wire_len, wire_time_s
from hil_bench.link.stats import LateReply
from hil_bench.runner.pacing import SPIN_S


def run_figures(arr: np.ndarray, cfg: RunConfig, *, target: str, fall_time: float | None,
                log: list[dict[str, Any]], link_events: list[dict[str, Any]] | None = None
                ) -> dict[str, Any]:
    """``summarize``, and for a scenario with events their log and figures."""
    s = summarize(arr, cfg, target=target, fall_time=fall_time)
    if cfg.scenario.events:
        s.update(event_figures(arr, cfg.vehicle.sampling.rate_hz, log,
                               link_events if cfg.scenario.link_events else None, fall_time))
    return s


def outcome(s: dict[str, Any], cfg: RunConfig, *, completed: bool, stopped_by: str | None,
            error: str | None) -> dict[str, Any]:
    """``s`` with how the run ended and, if the scenario has any, its expectations."""
    s.update({"completed": completed, "stopped_by": stopped_by, "error": error})
    if cfg.scenario.expect.items():
        s["expectations"] = evaluate(cfg.scenario.expect, s)
        s["expectations_failed"] = len(failed(s["expectations"]))
    return s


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


def timing(arr: np.ndarray, *, baud: int, f_cpu: int | None, period_s: float | None = None,
           late: list[LateReply] | None = None) -> dict[str, Any]:
    """A HIL run's timing: round trips against their physical floor, lateness, the MCU's
    control step (over the samples it answered), and whose lateness each deadline miss was
    (``late``, the endpoint's record of them; docs/bench.md, "What the numbers mean")."""
    cycles = arr["fw_cycles"][arr["missed"] == 0].astype(float)
    med_cycles = float(np.median(cycles)) if len(cycles) else 0.0
    out: dict[str, Any] = {
        "rtt_ms": percentiles(arr["rtt_ms"].astype(float)),
        "rtt_limit_ms": rtt_limit_ms(baud, med_cycles, f_cpu) if f_cpu else None,
        "lateness_us": percentiles(arr["lateness_us"].astype(float)),
        "fw_cycles": {"p50": med_cycles, "max": float(cycles.max()) if len(cycles) else 0.0},
    }
    if late is not None and f_cpu and period_s:
        # the steps the MCU is known to have taken: in time, and those answered late
        steps = np.concatenate([cycles, [r.cycles for r in late if r.cycles is not None]])
        rtt = arr["rtt_ms"][arr["missed"] == 0].astype(float)
        rtt = rtt[np.isfinite(rtt)]
        typical = Typical(cycles=float(np.median(steps)) if len(steps) else 0.0,
                          rtt_s=float(np.median(rtt)) * 1e-3 if len(rtt) else 0.0)
        causes = [attribute(r, period_s=period_s, wire_s=wire_s(baud), f_cpu=f_cpu,
                            typical=typical) for r in late]
        out["late_replies"] = {c: causes.count(c) for c in LATE_CAUSES}
        first = zip(late[:LATE_LISTED], causes, strict=False)  # causes: one per miss
        out["late_replies_first"] = [[r.k, c] for r, c in first]
    return out


def wire_s(baud: int) -> float:
    """SENSOR and ACTUATE on the wire at ``baud`` [s]."""
    return wire_time_s(wire_len(MsgType.SENSOR) + wire_len(MsgType.ACTUATE), baud)


def rtt_limit_ms(baud: int, fw_cycles: float, f_cpu: int) -> float:
    """The physical floor of a round trip: SENSOR and ACTUATE on the wire plus the step."""
    return 1e3 * (wire_s(baud) + fw_cycles / f_cpu)


# Whose lateness a deadline miss was, in this order of precedence (docs/bench.md):
LATE_CAUSES = ("mcu", "host", "vmcu", "link")
HOST_SLACK_S = SPIN_S  # the bench looking at a deadline later than its pacer's own margin
LATE_LISTED = 20  # late_replies_first: the first misses, each with its cause


@dataclass(frozen=True)
class Typical:
    """A run's median control step (of the answers in time and late) and median round
    trip (of the answers in time): what a miss is measured against."""

    cycles: float  # [MCU cycles]
    rtt_s: float


def attribute(r: LateReply, *, period_s: float, wire_s: float, f_cpu: int,
              typical: Typical) -> str:
    """Whose lateness the deadline miss ``r`` was; docs/bench.md, "What the numbers mean",
    says the same. The step is its late answer's cycles (the run's median step if no
    answer came); the time it had is from its SENSOR to its deadline; the round trip it
    needed is the run's median (at least the floor: both frames' wire time and the step):

    - "mcu": the floor is longer than the period: the firmware's step overran it;
    - "host": the bench was late past its slack: its answer had come when the bench gave
      up, more than HOST_SLACK_S past the deadline (it looked too late), or the step began
      so late that its time was shorter than the round trip needs (after a miss the MCU
      gets no extra time: runner/pacing.py);
    - "vmcu": the virtual MCU's clock fell behind wall time, during the step's time, by
      more than that time's slack over the round trip: the emulator was slow, not the
      firmware;
    - "link": none of these: the bench and the MCU were on time, the frames were late or
      lost between them (link faults, the pty, a board's USB adapter).
    """
    cycles = typical.cycles if r.cycles is None else r.cycles
    floor = wire_s + cycles / f_cpu
    if floor > period_s:
        return "mcu"
    needed = max(floor, typical.rtt_s)
    had = r.reply_by - r.sent
    answer_was_in = r.answered is not None and r.answered <= r.gave_up
    if (answer_was_in and r.gave_up - r.reply_by > HOST_SLACK_S) or had < needed:
        return "host"
    if r.vmcu_behind_ms * 1e-3 > had - needed:
        return "vmcu"
    return "link"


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
