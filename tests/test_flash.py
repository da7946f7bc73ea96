"""hil-bench flash through real avrdude into the virtual MCU's real Arduino bootloaders."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest
from vmcu_helpers import read_hex, run_command, wait_for_echo

from hil_bench import flash
from hil_bench.boards import BOARDS
from hil_bench.commands import flash as flash_cmd
from hil_bench.errors import RunError, UserError
from hil_bench.vmcu import VirtualMCU

needs_avrdude = pytest.mark.skipif(shutil.which("avrdude") is None, reason="avrdude missing")


@pytest.fixture(scope="module")
def fw(testfw: Path) -> Path:
    return testfw


@needs_avrdude
@pytest.mark.parametrize("board", ["nano-old", "uno"])
def test_flash_virtual_board(fw: Path, tmp_path: Path, board: str) -> None:
    boot = "nano-old" if board == "nano-old" else "uno"
    if not BOARDS[boot].bootloader_hex.exists():
        pytest.skip(f"no bootloader for {boot} (Debian's arduino-core-avr)")
    app = fw / "echo.hex"
    saved = tmp_path / "flash.hex"
    with VirtualMCU(bootloader=boot, flash_out=saved) as mcu:
        t0 = time.monotonic()
        code, line = run_command(
            flash_cmd.register, ["flash", "--board", board, "--port", mcu.port, "--hex", str(app)]
        )
        t_flash = time.monotonic() - t0
        assert code == 0, line
        t_echo = wait_for_echo(mcu.port)  # the bootloader started the application
    mem = read_hex(saved)
    want = read_hex(app)
    assert {a: mem.get(a) for a in want} == want  # what avrdude verified is in the flash
    boot_base = min(read_hex(BOARDS[boot].bootloader_hex))
    assert all(a in want or a >= boot_base or v == 0xFF for a, v in mem.items())
    print(
        f"\n{board}: {len(want)} bytes written and verified in {t_flash:.2f} s, "
        f"application answered {t_echo:.2f} s after the port was opened"
    )


@needs_avrdude
def test_flash_api_reports_bytes(fw: Path) -> None:
    with VirtualMCU(bootloader="nano-old") as mcu:
        res = flash.flash("nano-old", mcu.port, fw / "echo.hex")
    assert res.bytes_verified == len(read_hex(fw / "echo.hex"))


def test_missing_hex(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port = tmp_path / "tty"
    port.touch()
    code, line = run_command(
        flash_cmd.register,
        ["flash", "--board", "uno", "--port", str(port), "--hex", str(tmp_path / "no.hex")],
    )
    assert code == 2
    assert "HEX file not found" in line
    assert capsys.readouterr().err.strip() == line  # one line


def test_default_hex_not_built(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(flash, "DEFAULT_HEX", tmp_path / "firmware/build/avr/hil_fw.hex")
    port = tmp_path / "tty"
    port.touch()
    with pytest.raises(UserError, match="firmware is not built") as e:
        flash.flash("uno", str(port))
    assert e.value.code == 2


def test_not_a_hex(tmp_path: Path) -> None:
    (tmp_path / "tty").touch()
    bad = tmp_path / "fw.hex"
    bad.write_bytes(b"\x7fELF....")
    with pytest.raises(UserError, match="not an Intel HEX"):
        flash.flash("uno", str(tmp_path / "tty"), bad)


def test_missing_port(fw: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, line = run_command(
        flash_cmd.register,
        ["flash", "--board", "nano", "--port", "/dev/ttyNOPE9", "--hex", str(fw / "echo.hex")],
    )
    assert code == 2
    assert "port not found: /dev/ttyNOPE9" in line
    assert capsys.readouterr().err.strip() == line


def test_avrdude_missing(fw: Path, tmp_path: Path) -> None:
    (tmp_path / "tty").touch()
    with pytest.raises(UserError, match="avrdude not found"):
        flash.flash("uno", str(tmp_path / "tty"), fw / "echo.hex", avrdude="/nonexistent/avrdude")


@needs_avrdude
def test_avrdude_failing_shows_its_last_line(fw: Path, tmp_path: Path) -> None:
    # data beyond the 32 KiB flash: avrdude syncs with the bootloader, then refuses
    big = tmp_path / "big.hex"
    big.write_text(":020000040001F9\n:0100000000FF\n:00000001FF\n")
    with VirtualMCU(bootloader="nano-old") as mcu, pytest.raises(RunError) as e:
        flash.flash("nano-old", mcu.port, big)
    msg = str(e.value)
    assert msg.startswith("avrdude failed (exit 1): ") and "\n" not in msg
    assert "Thank you" not in msg and "TIOCM" not in msg
    assert "out of range" in msg
    print(f"\n{msg}")


@needs_avrdude
def test_avrdude_failing_without_a_bootloader(fw: Path) -> None:
    # the plain echo firmware answers avrdude with its own bytes: never in sync
    with VirtualMCU(fw / "echo.elf", pacing="realtime") as mcu, pytest.raises(RunError) as e:
        flash.flash("uno", mcu.port, fw / "echo.hex")
    print(f"\n{e.value}")
    assert "avrdude failed" in str(e.value)


def test_command_line_per_board() -> None:
    for board, prog, baud in [
        ("uno", "arduino", 115200),
        ("nano", "arduino", 115200),
        ("nano-old", "arduino", 57600),
    ]:
        cmd = flash.avrdude_command("avrdude", board, "/dev/ttyUSB0", Path("fw.hex"))
        assert cmd == [
            "avrdude",
            "-c",
            prog,
            "-p",
            "m328p",
            "-P",
            "/dev/ttyUSB0",
            "-b",
            str(baud),
            "-U",
            "flash:w:fw.hex:i",
        ]


def test_last_meaningful_line() -> None:
    out = (
        "avrdude: stk500_recv(): programmer is not responding\n"
        "avrdude: stk500_getsync() attempt 10 of 10: not in sync: resp=0x00\n"
        'avrdude OS error: ioctl("TIOCMGET"): Inappropriate ioctl for device\n'
        "\navrdude done.  Thank you.\n\n"
    )
    assert flash.last_meaningful_line(out) == (
        "stk500_recv(): programmer is not responding; "
        "stk500_getsync() attempt 10 of 10: not in sync: resp=0x00"
    )
    out2 = (
        "avrdude: erasing chip\n"
        "avrdude error: address 0x10001 out of range at line 2 of big.hex\n"
        "avrdude error: read from file big.hex failed\n"
        'avrdude OS error: ioctl("TIOCMGET"): Inappropriate ioctl for device\n'
        "\navrdude done.  Thank you.\n"
    )
    assert flash.last_meaningful_line(out2) == (
        "address 0x10001 out of range at line 2 of big.hex; read from file big.hex failed"
    )
    out3 = (  # avrdude 7.1 on a HEX with a bad checksum: the cause is two lines up
        "avrdude: erasing chip\n"
        "avrdude error: checksum mismatch at line 2 of bad.hex\n"
        "        checksum=0xaa, computed checksum=0xe0\n"
        "avrdude error: read from file bad.hex failed\n"
        'avrdude OS error: ioctl("TIOCMGET"): Inappropriate ioctl for device\n'
        "\navrdude done.  Thank you.\n"
    )
    assert flash.last_meaningful_line(out3) == (
        "checksum mismatch at line 2 of bad.hex; read from file bad.hex failed"
    )
