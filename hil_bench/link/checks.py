"""What the MCU sends is checked before it is used: a firmware that does not match the run
is refused (UserError, exit 2: flash the right one), and a value no firmware of this protocol
can send ends the run (RunError, exit 1) with one line naming the message and the field."""

from __future__ import annotations

import math

from hil_bench.errors import RunError, UserError
from hil_bench.link.protocol import (
    DUTY_FULL_SCALE,
    MODE_CODES,
    PROTOCOL_VERSION,
    Actuate,
    ErrorCode,
    Flag,
    Hello,
    Status,
)

KNOWN_FLAGS = sum(int(f) for f in Flag)
F_CPU_RANGE = (1_000_000, 100_000_000)  # [Hz]: any AVR, and then some
RAM_MAX = 65_536  # [bytes]: more than any AVR has


def check_hello(hello: Hello) -> None:
    """What every firmware's HELLO must say: this protocol's version and sane fields (what
    else is checked depends on whose firmware it is: hil_bench.firmware)."""
    if hello.version != PROTOCOL_VERSION:
        raise UserError(
            f"firmware speaks protocol version {hello.version}, the bench {PROTOCOL_VERSION}:"
            " build and flash matching firmware"
        )
    lo, hi = F_CPU_RANGE
    if not lo <= hello.f_cpu <= hi:
        raise RunError(f"HELLO field f_cpu = {hello.f_cpu}: not a clock rate "
                       f"({lo:,} to {hi:,} Hz)")
    if hello.mode not in MODE_CODES.values():
        codes = ", ".join(map(str, MODE_CODES.values()))
        raise RunError(f"HELLO field mode = {hello.mode}: not a controller mode ({codes})")


def check_actuate(a: Actuate) -> None:
    """Duties within full scale, known flags, finite diagnostics."""
    for name in ("duty_l", "duty_r"):
        v = getattr(a, name)
        if abs(v) > DUTY_FULL_SCALE:
            raise RunError(f"ACTUATE field {name} = {v}: beyond full scale "
                           f"+-{DUTY_FULL_SCALE}")
    _flags("ACTUATE", a.flags)
    for name in ("pitch", "torque", "h_hat"):
        if not math.isfinite(getattr(a, name)):
            raise RunError(f"ACTUATE field {name} = {getattr(a, name)}: not a finite number")


def check_status(s: Status) -> None:
    """Known flags and error code, a stack reading that fits the RAM."""
    _flags("STATUS", s.flags)
    if s.error not in set(ErrorCode):
        raise RunError(f"STATUS field error = {s.error}: not an error code "
                       f"(0 to {max(ErrorCode)})")
    if s.stack_free > RAM_MAX:
        raise RunError(f"STATUS field stack_free = {s.stack_free}: more than any AVR's RAM")


def _flags(what: str, flags: int) -> None:
    if flags & ~KNOWN_FLAGS:
        raise RunError(f"{what} field flags = 0x{flags:02x}: unknown bits "
                       f"0x{flags & ~KNOWN_FLAGS:02x}")
