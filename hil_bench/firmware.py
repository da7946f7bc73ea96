"""The firmware under test, and the one place that decides what its HELLO must say.

"ours" is the firmware built from config/ for the run (the virtual MCU's, or a board
flashed with it): its parameter hash and controller mode must be the run's. "foreign" is
anyone else's firmware that speaks docs/protocol.md (``--elf FILE`` in the virtual MCU,
``--port DEV --foreign`` on a board): its HELLO is checked for the protocol version and
sane fields only, since its parameters and its controller are its own. Every path
(``hil-bench run``, ``hil_bench.run``, pytest's ``--hil-elf``, sweeps, push-limit) goes
through ``FirmwareUnderTest``; docs/protocol.md (Handshake) has the table of the checks.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil_bench.errors import UserError
from hil_bench.link.checks import check_hello
from hil_bench.link.protocol import MODE_CODES, Hello

ELF_MAGIC = b"\x7fELF"
MODE_NAMES = {code: name for name, code in MODE_CODES.items()}


@dataclass(frozen=True)
class FirmwareUnderTest:
    """``kind`` "ours" or "foreign"; a foreign one is ``elf`` (run in the virtual MCU) or
    the firmware already on the board at ``port``."""

    kind: str = "ours"
    elf: Path | None = None
    port: str = ""

    @property
    def foreign(self) -> bool:
        return self.kind == "foreign"

    @property
    def where(self) -> str:
        """The file or the port that names a foreign firmware ("" for ours)."""
        return str(self.elf) if self.elf is not None else self.port

    def check_hello(self, hello: Hello, *, param_hash: int, mode: int) -> None:
        """Refuse firmware that does not fit the run (``param_hash``, ``mode``: the run's).
        Foreign: the protocol and the fields only. Ours: also the controller mode (first:
        it names the option that fixes it), then the parameter hash."""
        check_hello(hello)
        if self.foreign:
            return
        if hello.mode != mode:
            fw, want = _mode_name(hello.mode), _mode_name(mode)
            raise UserError(
                f"firmware controller mode {hello.mode} ({fw}), the run's is {mode} ({want}):"
                f" give --controller {fw} to run this firmware, or flash firmware built for"
                f" {want} (or --foreign to run it with its own parameters)")
        if hello.param_hash != param_hash:
            raise UserError(
                f"firmware parameter hash 0x{hello.param_hash:08x} differs from the run's"
                f" 0x{param_hash:08x}: the firmware was built from other parameters; build it"
                " from this run's scenario (make -C firmware avr SCENARIO=FILE, a scenario"
                " file with this run's --controller and --delay) and flash it, or give"
                " --foreign to run it with its own parameters")

    def block(self, *, file: Path | None = None, port: str = "") -> dict[str, Any]:
        """What firmware.json and the summary's ``firmware`` add to HELLO's fields: the
        kind, and the file that ran in the virtual MCU or the board's port."""
        out: dict[str, Any] = {"kind": self.kind}
        if file is not None:
            out["file"] = str(file)
        if port:
            out["port"] = port
        return out


# The summary's keys that describe the scenario's controller: not what foreign firmware ran.
CONTROLLER_KEYS = ("controller", "predict_delay_samples", "tdc_delay_samples")


OURS = FirmwareUnderTest()


def foreign_elf(path: str | os.PathLike[str], what: str = "--elf") -> FirmwareUnderTest:
    """A foreign ELF for the virtual MCU, checked before any work: it exists, is readable
    and is an ELF file (UserError naming ``what`` and the path)."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            magic = f.read(len(ELF_MAGIC))
    except FileNotFoundError:
        raise UserError(f"{what} {p}: file not found") from None
    except IsADirectoryError:
        raise UserError(f"{what} {p}: a directory, not an ELF file") from None
    except OSError as e:
        raise UserError(f"{what} {p}: cannot read it: {e.strerror}") from None
    if magic != ELF_MAGIC:
        raise UserError(f"{what} {p}: not an ELF file (give the firmware's .elf, not its "
                        ".hex or .bin)")
    return FirmwareUnderTest("foreign", elf=p.resolve())


def foreign_port(port: str) -> FirmwareUnderTest:
    """The firmware already on the board at ``port`` (``--port DEV --foreign``)."""
    return FirmwareUnderTest("foreign", port=port)


def label(summary: dict[str, Any]) -> str | None:
    """``firmware: FILE_OR_PORT, mode N (foreign)`` for a run of foreign firmware (None for
    ours): what the summary's lines and pytest's report say instead of the controller."""
    fw = summary.get("firmware") or {}
    if fw.get("kind") != "foreign":
        return None
    where = fw.get("file") or fw.get("port") or "?"
    return f"firmware: {where}, mode {fw.get('mode', '?')} (foreign)"


def _mode_name(code: int) -> str:
    return MODE_NAMES.get(code, str(code))
