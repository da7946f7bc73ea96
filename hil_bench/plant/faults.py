"""Sensor and actuator faults of the plant: what a scenario's ``fault = {...}`` may say, and
the state of the faults active at a sample (docs/faults.md).

Each kind takes at most one parameter (named with its unit) and, for the parts there are
two of, a ``side``. Several active faults combine: biases add, noises add in power, full
scales, limits and battery voltages take the smallest, torque factors multiply, edge-loss
probabilities combine as independent losses. The ``active_faults`` column records the
bits of the active kinds (``Kind.bit``; bit ``LINK_BIT`` is a link event).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil_bench.schema import ConfigError, p, pos

SIDES = ("left", "right", "both")


@dataclass(frozen=True)
class Kind:
    bit: int
    param: str | None  # its one parameter, None: none
    sided: bool  # one of two parts (encoders, motors, H-bridge channels)
    what: str


KINDS: dict[str, Kind] = {
    "gyro_stuck": Kind(0, None, False, "the gyro's output freezes at its last value"),
    "gyro_bias": Kind(1, "value_dps", False, "the gyro's bias steps by value_dps"),
    "gyro_noise": Kind(2, "std_dps", False, "extra white noise of std_dps rms per sample"),
    "gyro_saturation": Kind(3, "full_scale_dps", False, "the gyro clips at +-full_scale_dps"),
    "accel_stuck": Kind(4, None, False, "both accelerometer axes freeze at their last values"),
    "accel_saturation": Kind(5, "full_scale_g", False,
                             "both accelerometer axes clip at +-full_scale_g"),
    "encoder_dropout": Kind(6, None, True, "the encoder's counts freeze (every edge is lost)"),
    "encoder_miscount": Kind(7, "loss", True, "each encoder edge is lost with probability loss"),
    "motor_weak": Kind(8, "factor", True, "the motor's torque constant (and back-EMF) x factor"),
    "motor_dead": Kind(9, None, True, "the motor's winding is open: no current, no torque"),
    "battery_sag": Kind(10, "v_bat", False, "the battery voltage drops to v_bat [V]"),
    "current_limit": Kind(11, "i_max", True, "the H-bridge current limit drops to i_max [A]"),
}
LINK_BIT = 12  # the active_faults bit of a link event (HIL runs)
PARAMS = ("value_dps", "std_dps", "full_scale_dps", "full_scale_g", "loss", "factor", "v_bat",
          "i_max")


@dataclass(frozen=True)
class FaultSpec:
    """A scenario event's ``fault = { kind = "...", <param> = ..., side = ..., duration_s }``."""

    kind: str = p(choices=tuple(KINDS))
    side: str | None = p(None, choices=SIDES)  # sided kinds; absent: both
    duration_s: float | None = pos(None, hi=1e6)  # absent: to the end of the run
    value_dps: float | None = p(None, lo=-2000.0, hi=2000.0)
    std_dps: float | None = p(None, lo=0.0, hi=2000.0)
    full_scale_dps: float | None = pos(None, hi=2000.0)
    full_scale_g: float | None = pos(None, hi=16.0)
    loss: float | None = p(None, lo=0.0, hi=1.0)
    factor: float | None = p(None, lo=0.0, hi=10.0)
    v_bat: float | None = pos(None, hi=1000.0)
    i_max: float | None = pos(None, hi=10000.0)

    def check(self, where: str) -> None:
        kind = KINDS[self.kind]
        for name in PARAMS:
            if getattr(self, name) is not None and name != kind.param:
                takes = f"takes {kind.param}" if kind.param else "takes no parameter"
                raise ConfigError(f"{where}: {name} is not a parameter of {self.kind} ({takes})")
        if kind.param is not None and getattr(self, kind.param) is None:
            raise ConfigError(f"{where}: {self.kind} needs {kind.param}")
        if self.side is not None and not kind.sided:
            raise ConfigError(f"{where}: {self.kind} has no side (only encoder, motor and "
                              "current-limit faults do)")

    @property
    def value(self) -> float:
        param = KINDS[self.kind].param
        return math.nan if param is None else getattr(self, param)

    def sides(self) -> tuple[int, ...]:
        """0 left, 1 right."""
        return {"left": (0,), "right": (1,)}.get(self.side or "both", (0, 1))

    def label(self) -> str:
        param = KINDS[self.kind].param
        text = self.kind + (f" {param}={self.value:g}" if param else "")
        return text + (f" ({self.side})" if self.side else "")


@dataclass
class SensorEffects:
    """What the active faults do to the raw sensors (the identity when none is active)."""

    gyro_stuck: bool = False
    gyro_bias_dps: float = 0.0
    gyro_noise_dps: float = 0.0
    gyro_full_scale_dps: float = math.inf
    accel_stuck: bool = False
    accel_full_scale_g: float = math.inf
    edge_loss: tuple[float, float] = (0.0, 0.0)  # per encoder

    @property
    def any(self) -> bool:
        return self != SensorEffects()


@dataclass
class MotorEffects:
    """What the active faults do to the motors and the H-bridge (None: as configured)."""

    factor: tuple[float, float] = (1.0, 1.0)
    i_max: tuple[float | None, float | None] = (None, None)
    v_bat: float | None = None


class ActiveFaults:
    """The faults active now; ``sensor`` and ``motor`` say what they do together."""

    def __init__(self) -> None:
        self._active: list[FaultSpec] = []
        self.link = False
        self.sensor = SensorEffects()
        self.motor = MotorEffects()

    def start(self, f: FaultSpec) -> None:
        self._active.append(f)
        self._combine()

    def end(self, f: FaultSpec) -> None:
        self._active.remove(f)
        self._combine()

    @property
    def mask(self) -> int:
        bits = (1 << KINDS[f.kind].bit for f in self._active)
        return sum(set(bits)) | (1 << LINK_BIT if self.link else 0)

    def _combine(self) -> None:
        s, m = SensorEffects(), MotorEffects()
        keep = [1.0, 1.0]  # probability an edge is kept, per encoder
        factor, i_max = [1.0, 1.0], [None, None]
        noise_power = 0.0
        for f in self._active:
            k = f.kind
            if k == "gyro_stuck":
                s.gyro_stuck = True
            elif k == "gyro_bias":
                s.gyro_bias_dps += f.value
            elif k == "gyro_noise":
                noise_power += f.value**2
            elif k == "gyro_saturation":
                s.gyro_full_scale_dps = min(s.gyro_full_scale_dps, f.value)
            elif k == "accel_stuck":
                s.accel_stuck = True
            elif k == "accel_saturation":
                s.accel_full_scale_g = min(s.accel_full_scale_g, f.value)
            elif k == "battery_sag":
                m.v_bat = f.value if m.v_bat is None else min(m.v_bat, f.value)
            for i in f.sides() if KINDS[k].sided else ():
                if k in ("encoder_dropout", "encoder_miscount"):
                    keep[i] *= 1.0 - (1.0 if k == "encoder_dropout" else f.value)
                elif k in ("motor_weak", "motor_dead"):
                    factor[i] *= 0.0 if k == "motor_dead" else f.value
                if k == "motor_dead" or k == "current_limit":
                    limit = 0.0 if k == "motor_dead" else f.value
                    i_max[i] = limit if i_max[i] is None else min(i_max[i], limit)
        s.gyro_noise_dps = math.sqrt(noise_power)
        s.edge_loss = (1.0 - keep[0], 1.0 - keep[1])
        m.factor, m.i_max = (factor[0], factor[1]), (i_max[0], i_max[1])
        self.sensor, self.motor = s, m
