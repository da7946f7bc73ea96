"""What a run's ``target`` names, made ready: "sil" (the core's host build in-process),
"vmcu" (the firmware built for the run, or a foreign ELF, in a virtual MCU started for it)
or a serial port (a board already flashed, with ours or, ``foreign``, its own firmware).
Each gives a controller endpoint; what it started is stopped by the ExitStack it is
entered into."""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil_bench.boards import check_usart_baud
from hil_bench.build import build_firmware
from hil_bench.config import RunConfig
from hil_bench.core import Params
from hil_bench.errors import RunError, UserError
from hil_bench.firmware import OURS, FirmwareUnderTest, foreign_elf, foreign_port
from hil_bench.link import FaultConfig, FaultyTransport, Link, open_transport
from hil_bench.link.protocol import DEFAULT_BAUD, Status, StatusRequest
from hil_bench.link.transport import Transport
from hil_bench.params import params_for_run, params_hash
from hil_bench.runner.endpoints import CoreEndpoint, Endpoint, SerialEndpoint
from hil_bench.runner.pacing import PACINGS
from hil_bench.scenario_io import write_resolved


@dataclass(frozen=True)
class Target:
    """A checked target: ``kind`` "sil", "vmcu" or "serial" (a board at ``port``)."""

    kind: str
    pacing: str  # the pacer: "lockstep" or "realtime"
    port: str = ""
    baud: int = DEFAULT_BAUD
    faults: FaultConfig | None = None
    firmware: FirmwareUnderTest = OURS  # what runs on the MCU (not for "sil")


def check_target(target: str, pacing: str | None, baud: int,
                 faults: str | FaultConfig | None, elf: str | Path | None = None,
                 foreign: bool = False) -> Target:
    """The run's target and link options, checked before any work (UserError: exit 2).
    ``elf``: a foreign firmware for the virtual MCU; ``foreign``: the board at the port
    runs its own firmware."""
    kind = target if target in ("sil", "vmcu") else "serial"
    if pacing is not None and pacing not in PACINGS:
        raise UserError(f"--mode {pacing!r}: the pacing must be one of {', '.join(PACINGS)}")
    if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
        raise UserError(f"--baud {baud}: must be a positive number of bits per second")
    if isinstance(faults, str):
        try:
            faults = FaultConfig.parse(faults)
        except ValueError as e:
            raise UserError(str(e)) from None  # "faults: drop=...: ..." names the option
    if faults is not None and kind == "sil":
        raise UserError("--faults: link faults need a link: give a HIL target (vmcu or a port)")
    if kind == "serial" and not os.path.exists(target) and "://" not in target:
        raise UserError(f"serial port {target} does not exist")
    firmware = _firmware(kind, target, elf, foreign)
    if kind == "vmcu" and not firmware.foreign:
        check_usart_baud(baud)  # our firmware is built for it
    default = "lockstep" if kind == "sil" else "realtime"
    return Target(kind, pacing or default, target if kind == "serial" else "", baud, faults,
                  firmware)


def _firmware(kind: str, target: str, elf: str | Path | None,
              foreign: bool) -> FirmwareUnderTest:
    """The firmware under test the target's options name (hil_bench.firmware)."""
    if elf is not None:
        if kind != "vmcu":
            raise UserError(f"--elf {elf}: a firmware ELF runs in the virtual MCU, not on "
                            f"{'the host (sil)' if kind == 'sil' else target}"
                            + ("" if kind == "sil" else ": for a board running its own "
                               "firmware give --port DEV --foreign"))
        return foreign_elf(elf)
    if foreign:
        if kind != "serial":
            raise UserError("--foreign: names a board running its own firmware, with "
                            "--port DEV (for the virtual MCU give --elf FILE)")
        return foreign_port(target)
    return OURS


def firmware_for(run: RunConfig, baud: int, params: Params | None = None) -> Path:
    """The firmware ELF for ``run``'s parameters (``params``, when the caller has them
    already) with its USART at ``baud`` (built if needed; the virtual MCU's UART is paced
    by the firmware's own baud setting). Built from a scratch copy of the scenario: a
    failed build leaves no half run directory."""
    param_hash = params_hash(params if params is not None else params_for_run(run))
    with tempfile.TemporaryDirectory(prefix="hil-bench-build-") as tmp:
        write_resolved(run, Path(tmp) / "scenario.toml")
        return build_firmware(param_hash, Path(tmp) / "scenario.toml", baud)


@dataclass
class Opened:
    """A target made ready: its endpoint, what firmware.json adds for it, and the virtual
    MCU if one was started (its exit report is known once ``stack`` has closed)."""

    endpoint: Endpoint
    firmware_extra: dict[str, Any]
    vmcu: Any = None


Wrap = Callable[[Transport], Transport]


def open_endpoint(run: RunConfig, t: Target, stack: contextlib.ExitStack,
                  wrap: Wrap | None = None) -> Opened:
    """The endpoint for target ``t``, handshake done. Everything started for it is closed
    by ``stack``. ``wrap`` may put a transport of its own around the port's (a test's
    link fault, say), inside the fault injection of ``t.faults``."""
    params = params_for_run(run)  # once per run: the firmware's hash and the handshake's
    if t.kind == "sil":
        return Opened(CoreEndpoint(params), {})
    if t.kind == "serial":
        ep = _serial_endpoint(run, t, t.port, params, None, stack, wrap)
        check_vmcu_pacing(ep.link, t.port, t.pacing)
        return Opened(ep, t.firmware.block(port=t.port))
    from hil_bench.vmcu import VirtualMCU

    elf = t.firmware.elf or firmware_for(run, t.baud, params)
    # lockstep: each SENSOR advances the MCU's clock by one period, as the plant's
    step_ms = 1e3 / run.vehicle.sampling.rate_hz if t.pacing == "lockstep" else None
    # baud: a firmware whose UART runs at another rate than the link's is refused
    mcu = stack.enter_context(VirtualMCU(elf, pacing=t.pacing, step_ms=step_ms, baud=t.baud))
    ep = _serial_endpoint(run, t, mcu.port, params, mcu.check, stack, wrap)
    ep.vmcu_behind = mcu.behind_ms  # a late reply may be the emulator's, not the firmware's
    return Opened(ep, {"elf": str(elf), **t.firmware.block(file=elf)}, mcu)


def _serial_endpoint(run: RunConfig, t: Target, port: str, params: Params,
                     check_alive: Callable[[], None] | None, stack: contextlib.ExitStack,
                     wrap: Wrap | None) -> SerialEndpoint:
    transport: Transport = open_transport(port, t.baud)
    stack.callback(transport.close)
    if wrap is not None:
        transport = wrap(transport)
    faulty = None
    if (t.faults is not None and t.faults.active) or run.scenario.link_events:
        transport = faulty = FaultyTransport(transport, t.faults or FaultConfig())
    ep = SerialEndpoint(Link(transport), port, t.kind, 1.0 / run.vehicle.sampling.rate_hz,
                        check_alive, faulty)
    try:
        ep.handshake(params, t.firmware)
    except RunError as e:
        if t.faults is not None and t.faults.active:  # the likelier cause: say so
            raise RunError(f"{e} (with the link faults {t.faults} injected)") from None
        raise
    return ep


PROBE_S = 0.2  # [s] of wall time over which a virtual MCU's clock is watched


def check_vmcu_pacing(link: Link, port: str, pacing: str) -> None:
    """A virtual MCU started by hand (``hil-bench vmcu``) behind ``port`` must pace its
    clock as the run does: lockstep holds emulated time between frames, so a real-time
    run's timing would be meaningless; a real-time one lets its timers run on between
    steps, so a lockstep run would not be repeatable. HELLO does not say; STATUS's
    uptime does: over PROBE_S of wall time a real-time MCU's clock advances as much, a
    lockstep one's by about one step (or, if it never sleeps, far more). Only on a pty:
    a board (USB serial) is real time and may be run either way."""
    if not os.path.realpath(port).startswith("/dev/pts/"):
        return
    mcu = _mcu_pacing(link)
    if mcu is None or mcu == pacing:
        return
    fix = ("--mode lockstep, or start it with hil-bench vmcu --mode realtime"
           if mcu == "lockstep" else "--mode realtime, or start it with hil-bench vmcu "
           "--mode lockstep")
    raise UserError(f"{port}: the virtual MCU there runs in {mcu}, the run's pacing is "
                    f"{pacing}: its {'timing' if pacing == 'realtime' else 'runs'} would "
                    f"mean nothing; run with {fix}")


def _mcu_pacing(link: Link) -> str | None:
    """"realtime" or "lockstep" from two STATUS uptimes PROBE_S apart (None: no STATUS,
    or an uptime that does not move: no clock to judge by)."""
    first = _uptime(link)
    t0 = link.clock()
    time.sleep(PROBE_S)  # the measurement's interval, not a wait for a state
    second = _uptime(link)
    wall = link.clock() - t0
    if first is None or second is None or second <= first:
        return None
    ratio = (second - first) * 1e-3 / wall
    # A real-time MCU catching up on a lag (it re-anchors past 250 ms) runs up to ~2x.
    return "realtime" if 0.3 <= ratio <= 3.0 else "lockstep"


def _uptime(link: Link) -> int | None:
    link.send(StatusRequest())
    frame = link.recv_type(Status, 0.5)
    return None if frame is None else frame.msg.uptime_ms  # type: ignore[union-attr]
