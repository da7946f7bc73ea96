"""A scenario's timed events: ``[[events]]`` tables, each with a time ``t`` and one action.

    [[events]]
    t = 2.0
    push = { force_n = 300.0, duration_s = 0.1 }      # on the body's COG
    [[events]]
    t = 3.0
    fault = { kind = "gyro_bias", value_dps = 2.0 }   # hil_bench.plant.faults.KINDS
    [[events]]
    t = 4.0
    link = { faults = "drop=1.0", duration_s = 0.2 }   # link faults, as --faults (HIL)

An event acts from the first sample at or after ``t`` (sample k = ceil(t / T)): a sensor
fault on that sample's reading, an actuator fault and a push from that sample's period on,
a link event from that sample's SENSOR on. Without ``duration_s`` a fault or a link event
lasts to the end of the run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil_bench.link.faults import FaultConfig
from hil_bench.plant.faults import FaultSpec
from hil_bench.schema import ConfigError, p, pos

ACTIONS = ("push", "fault", "link")


@dataclass(frozen=True)
class PushEvent:
    force_n: float = p(lo=-1e5, hi=1e5)  # horizontal, at the body's COG
    duration_s: float = pos(0.1, hi=1e3)


@dataclass(frozen=True)
class LinkEvent:
    faults: str = p()  # as --faults: "drop=1.0", "corrupt=0.01,dir=rx", ...
    duration_s: float | None = pos(None, hi=1e6)

    def check(self, where: str) -> None:
        try:
            FaultConfig.parse(self.faults)
        except ValueError as e:
            raise ConfigError(f"{where}: {e}") from None

    @property
    def config(self) -> FaultConfig:
        return FaultConfig.parse(self.faults)


@dataclass(frozen=True)
class Event:
    t: float = p(lo=0.0, hi=1e6)
    push: PushEvent | None = None
    fault: FaultSpec | None = None
    link: LinkEvent | None = None

    def check(self, where: str) -> None:
        given = [a for a in ACTIONS if getattr(self, a) is not None]
        if len(given) != 1:
            found = f"got {', '.join(given)}" if given else "got none"
            raise ConfigError(f"{where}: an event has one of push, fault, link ({found})")

    @property
    def action(self) -> str:
        return next(a for a in ACTIONS if getattr(self, a) is not None)

    @property
    def duration_s(self) -> float | None:
        return getattr(self, self.action).duration_s

    def label(self) -> str:
        if self.push is not None:
            return f"push {self.push.force_n:g} N for {self.push.duration_s:g} s"
        if self.fault is not None:
            return f"fault {self.fault.label()}"
        assert self.link is not None
        return f"link {self.link.faults}"


def sample_of(t: float, rate_hz: float) -> int:
    """The first sample at or after t (a time on a sample is that sample)."""
    return math.ceil(t * rate_hz - 1e-6)


def samples_of(duration_s: float, rate_hz: float) -> int:
    """How many samples an event of ``duration_s`` lasts (at least one)."""
    return max(1, round(duration_s * rate_hz))


def check_order(events: tuple[Event, ...], where: str) -> None:
    """Events come in time order, as the issue of a scenario reads them."""
    for i in range(1, len(events)):
        if events[i].t < events[i - 1].t:
            raise ConfigError(f"{where}: events[{i}].t = {events[i].t:g} is before "
                              f"events[{i - 1}].t = {events[i - 1].t:g}: list events in time "
                              "order")
