"""A scenario's ``[expect]`` table: conditions on the run's figures, checked at its end.

    [expect]
    fell = false
    max_abs_pitch_deg = { lt = 5.0 }
    deadline_misses = { le = 0 }
    failsafe_within_ms = { le = 60 }
    recovered_within_s = { le = 1.5 }

Each key is a figure of summary.json; a number alone means ``{ eq = number }``. The result
of each is PASS, FAIL or SKIP (a figure a run of this kind does not measure, such as
deadline misses in a SIL run); a run with a FAIL exits with code 3.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from hil_bench.schema import ConfigError, p

OPS = {"lt": ("<", float.__lt__), "le": ("<=", float.__le__), "gt": (">", float.__gt__),
       "ge": (">=", float.__ge__), "eq": ("==", float.__eq__)}


@dataclass(frozen=True)
class Condition:
    lt: float | None = p(None, lo=-1e12, hi=1e12)
    le: float | None = p(None, lo=-1e12, hi=1e12)
    gt: float | None = p(None, lo=-1e12, hi=1e12)
    ge: float | None = p(None, lo=-1e12, hi=1e12)
    eq: float | None = p(None, lo=-1e12, hi=1e12)

    @staticmethod
    def from_scalar(v: Any) -> Any:
        """``key = 3`` is ``key = { eq = 3 }``."""
        return {"eq": v} if isinstance(v, int | float) and not isinstance(v, bool) else v

    def check(self, where: str) -> None:
        if not self.bounds():
            raise ConfigError(f"{where}: give at least one of lt, le, gt, ge, eq")

    def bounds(self) -> list[tuple[str, float]]:
        return [(op, getattr(self, op)) for op in OPS if getattr(self, op) is not None]

    def holds(self, v: float) -> bool:
        return all(OPS[op][1](float(v), limit) for op, limit in self.bounds())

    def text(self) -> str:
        return " and ".join(f"{OPS[op][0]} {limit:g}" for op, limit in self.bounds())


def _cond() -> Any:
    return p(None)


@dataclass(frozen=True)
class Expect:
    fell: bool | None = p(None)
    max_abs_pitch_deg: Condition | None = _cond()
    rms_pitch_deg: Condition | None = _cond()
    max_abs_torque_nm: Condition | None = _cond()
    max_abs_duty: Condition | None = _cond()
    max_abs_est_error_deg: Condition | None = _cond()
    saturated_steps: Condition | None = _cond()
    deadline_misses: Condition | None = _cond()  # HIL
    failsafe_events: Condition | None = _cond()  # HIL
    resent_frames: Condition | None = _cond()  # HIL
    crc_errors: Condition | None = _cond()  # HIL
    failsafe_within_ms: Condition | None = _cond()  # HIL, real time, after a link event
    recovered_within_s: Condition | None = _cond()  # after the last event

    def items(self) -> list[tuple[str, bool | Condition]]:
        return [(f.name, getattr(self, f.name)) for f in dataclasses.fields(self)
                if getattr(self, f.name) is not None]


# Why a figure can be missing from a summary, by key (else: "not measured in this run").
_NOT_MEASURED = {
    "deadline_misses": "a SIL run has no deadlines (the core answers at once)",
    "failsafe_events": "a SIL run has no MCU failsafe",
    "resent_frames": "a SIL run has no link",
    "crc_errors": "a SIL run has no link",
    "failsafe_within_ms": "a SIL run has no link (its link events are skipped)",
}


def evaluate(expect: Expect, summary: dict[str, Any]) -> list[dict[str, Any]]:
    """One result per expectation: key, condition, measured value, PASS/FAIL/SKIP, why."""
    out = []
    for key, cond in expect.items():
        want = f"== {str(cond).lower()}" if isinstance(cond, bool) else cond.text()
        r: dict[str, Any] = {"key": key, "condition": want, "measured": plain(summary.get(key))}
        if key not in summary:
            r.update(result="SKIP", reason=_NOT_MEASURED.get(key, "not measured in this run"))
        elif summary[key] is None:
            r.update(result="FAIL", reason=summary.get(f"{key}_why", "not measured"))
        elif isinstance(cond, bool):
            r.update(result="PASS" if bool(summary[key]) == cond else "FAIL", reason=None)
        else:
            r.update(result="PASS" if cond.holds(summary[key]) else "FAIL", reason=None)
        out.append(r)
    return out


def plain(v: Any) -> Any:
    """A numpy scalar as the Python number it holds (its repr, ``np.float64(3.22)``, would
    otherwise show in pytest's assertion messages); anything else as it is."""
    item = getattr(v, "item", None)
    return item() if callable(item) and getattr(v, "shape", None) == () else v


def failed(results: list[dict[str, Any]] | None) -> list[dict[str, Any]]:
    return [r for r in results or () if r["result"] == "FAIL"]


def line(r: dict[str, Any]) -> str:
    """``PASS max_abs_pitch_deg = 3.21 (want < 5)``, ``SKIP deadline_misses: why``."""
    v = r["measured"]
    if r["result"] == "SKIP":
        return f"SKIP {r['key']}: {r['reason']}"
    shown = "none" if v is None else (str(v).lower() if isinstance(v, bool) else _num(v))
    why = f": {r['reason']}" if r.get("reason") else ""
    return f"{r['result']} {r['key']} = {shown} (want {r['condition']}){why}"


def _num(v: float) -> str:
    return f"{v:.4g}" if isinstance(v, float) and math.isfinite(v) else str(v)
