"""A scenario's events as the loop runs them: what to do at which sample, and their log.

``check`` finds a schedule's problems before any work; ``build`` gives, per sample, the
calls that start or end an event (the loop makes them at the start of that sample) and
the log that summary.json's ``events`` shows.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hil_bench.config import RunConfig
from hil_bench.errors import UserError
from hil_bench.events import Event, sample_of, samples_of
from hil_bench.plant import Plant
from hil_bench.runner.endpoints import Endpoint

Actions = dict[int, list[Callable[[], None]]]


@dataclass(frozen=True)
class _Push:
    start_s: float
    end_s: float
    force_n: float
    what: str  # for errors: "[push]" or "events[i]"


def check(cfg: RunConfig, target_kind: str, pacing: str) -> None:
    """Problems of the events for this run, before any work (UserError: exit 2)."""
    sc = cfg.scenario
    for i, e in enumerate(sc.events):
        if e.link is not None and target_kind != "sil" and pacing == "lockstep":
            raise UserError(f"{cfg.source}: events[{i}] (link at t = {e.t:g} s) needs real "
                            "time (--mode realtime): in lockstep the bench waits for every "
                            "answer, so a link loss never ends")
    _pushes(cfg)


def _pushes(cfg: RunConfig) -> list[_Push]:
    """Every push of the run in time order: the [push] table's and the events'. Two may not
    act in one sample period (the plant holds one push at a time)."""
    rate, sc = cfg.vehicle.sampling.rate_hz, cfg.scenario
    out = []
    if sc.push.force_n != 0.0 and sc.push.duration_s != 0.0:
        out.append(_Push(sc.push.time_s, sc.push.time_s + sc.push.duration_s, sc.push.force_n,
                         "[push]"))
    for i, e in enumerate(sc.events):
        if e.push is not None:
            start = sample_of(e.t, rate) / rate
            out.append(_Push(start, start + e.push.duration_s, e.push.force_n, f"events[{i}]"))
    out.sort(key=lambda q: q.start_s)
    for a, b in zip(out, out[1:], strict=False):
        if a.end_s > _period_start(b.start_s, rate):
            raise UserError(f"{cfg.source}: the push of {b.what} (at {b.start_s:g} s) overlaps "
                            f"the push of {a.what} (to {a.end_s:g} s): one push at a time, "
                            "the next from the sample after the last ends")
    return out


def _period_start(t: float, rate: float) -> float:
    """The start of the sample period holding t."""
    return int(t * rate + 1e-6) / rate


def build(cfg: RunConfig, plant: Plant, endpoint: Endpoint, target_kind: str
          ) -> tuple[Actions, list[dict[str, Any]]]:
    """The loop's calls by sample, and one log entry per event."""
    rate, steps = cfg.vehicle.sampling.rate_hz, cfg.steps
    actions: Actions = {}

    def at(k: int, call: Callable[[], None]) -> None:
        actions.setdefault(k, []).append(call)

    pushes = _pushes(cfg)
    if any(e.push is not None for e in cfg.scenario.events):
        for q in pushes:  # each installed at the start of the period it begins in
            at(int(q.start_s * rate + 1e-6),
               lambda q=q: plant.set_push(q.start_s, q.end_s, q.force_n))
    log = []
    for i, e in enumerate(cfg.scenario.events):
        k = sample_of(e.t, rate)
        end = None if e.duration_s is None else k + samples_of(e.duration_s, rate)
        entry = {"index": i, "what": e.label(), "t_s": e.t, "sample": k, "end_sample": end,
                 "fired": k < steps, "skipped": None}
        if e.fault is not None:
            at(k, lambda f=e.fault: plant.start_fault(f))
            if end is not None:
                at(end, lambda f=e.fault: plant.end_fault(f))
        elif e.link is not None:
            if target_kind == "sil":
                entry["skipped"] = "a SIL run has no link"
            else:
                _link(e, i, k, end, plant, endpoint, at)
        log.append(entry)
    return actions, log


def _link(e: Event, i: int, k: int, end: int | None, plant: Plant, endpoint: Endpoint,
          at: Callable[[int, Callable[[], None]], None]) -> None:
    assert e.link is not None
    cfg = e.link.config

    def start() -> None:
        plant.faults.link = True
        endpoint.start_link_event(i, cfg)

    def stop() -> None:
        plant.faults.link = False
        endpoint.end_link_event()

    at(k, start)
    if end is not None:
        at(end, stop)
