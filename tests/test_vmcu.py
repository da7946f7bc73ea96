"""The virtual MCU (sim/hil-vmcu on simavr) over a real pty, with the test firmware.

Timing figures are printed (pytest -s), never asserted tightly: the machines are noisy.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from vmcu_helpers import open_port, roundtrip, run_command, ticks
from waits import wait_for

from hil_bench import vmcu
from hil_bench.commands import vmcu as vmcu_cmd
from hil_bench.errors import RunError, UserError
from hil_bench.vmcu import VirtualMCU


@pytest.fixture(scope="module")
def fw(testfw: Path) -> Path:
    return testfw


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_echo_roundtrip(fw: Path, mode: str) -> None:
    rng = random.Random(4)
    with VirtualMCU(fw / "echo.elf", pacing=mode) as mcu, open_port(mcu.port) as ser:
        assert os.path.realpath(mcu.port) == mcu.pty
        times = []
        for _ in range(40):
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 33)))
            t0 = time.perf_counter()
            assert roundtrip(ser, data) == data
            times.append(time.perf_counter() - t0)
    assert mcu.stopped_by == signal.SIGTERM and mcu.report is not None
    print(
        f"\n{mode}: 40 echo round trips of 1-32 bytes at 250 kbaud, median "
        f"{statistics.median(times) * 1e3:.2f} ms; {mcu.report.line}"
    )


def _tick_rate(mcu: VirtualMCU, busy: bool, seconds: float = 0.6) -> tuple[float, list[int]]:
    """Emulated seconds per wall second, measured with the firmware's own 1 kHz ticks."""
    with open_port(mcu.port) as ser:
        ser.write(b"B" if busy else b"I")
        assert ser.read(1) == (b"B" if busy else b"I")
        seen = [ticks(ser)]
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            seen.append(ticks(ser))
        wall = time.perf_counter() - t0
    return (seen[-1] - seen[0]) / 1000.0 / wall, seen


def test_lockstep_is_faster_than_realtime(fw: Path) -> None:
    rates: dict[tuple[str, bool], float] = {}
    reports = {}
    for mode in ("realtime", "lockstep"):
        for busy in (True, False):
            with VirtualMCU(fw / "ticks.elf", pacing=mode) as mcu:
                rate, seen = _tick_rate(mcu, busy)
            rates[mode, busy] = rate
            reports[mode, busy] = mcu.report
            if mode == "lockstep" and not busy:
                # every query is a burst: one step (10 ms) of emulated time each, exactly
                steps = {b - a for a, b in zip(seen[1:], seen[2:], strict=False)}
                assert steps <= {9, 10, 11}, steps
    print()
    for (mode, busy), rate in rates.items():
        rep = reports[mode, busy]
        assert rep is not None
        print(
            f"{mode:8s} {'busy' if busy else 'idle+timer'}: {rate:6.2f}x real time by the "
            f"firmware's ticks; hil-vmcu: {rep.cycles / rep.wall_s / 1e6:.1f} M cycles/s"
        )
    for busy in (True, False):
        ratio = rates["lockstep", busy] / rates["realtime", busy]
        print(f"lockstep/realtime ({'busy' if busy else 'idle+timer'}): {ratio:.1f}x")
    assert rates["realtime", True] < 1.3 and rates["realtime", False] < 1.3  # paced
    assert rates["lockstep", True] > 1.2 * rates["realtime", True]
    assert rates["lockstep", False] > 3 * rates["realtime", False]


def test_lockstep_time_stands_still_between_frames(fw: Path) -> None:
    """A 50 ms failsafe would not fire while the host takes its time between frames."""
    with VirtualMCU(fw / "ticks.elf", pacing="lockstep") as mcu, open_port(mcu.port) as ser:
        ticks(ser)  # the first query may still fall into the boot's own step on a busy host
        time.sleep(0.1)
        a = ticks(ser)
        time.sleep(0.3)
        b = ticks(ser)
    assert b - a == 10  # one step, not the 300 ms the host waited
    with VirtualMCU(fw / "ticks.elf", pacing="realtime") as mcu, open_port(mcu.port) as ser:
        a = ticks(ser)
        time.sleep(0.3)
        b = ticks(ser)
    print(f"\nticks over a 300 ms pause: lockstep 10, realtime {b - a}")
    assert b - a > 150


def test_step_zero_delivers_at_once(fw: Path) -> None:
    with (
        VirtualMCU(fw / "ticks.elf", pacing="lockstep", step_ms=0) as mcu,
        open_port(mcu.port) as ser,
    ):
        seen = [ticks(ser) for _ in range(20)]
    assert seen[-1] - seen[0] <= 5  # well under a tick per query: time only runs on the wire


def test_crash_is_a_run_error(fw: Path) -> None:
    with (
        pytest.raises(RunError, match="crashed: jumped into erased flash") as e,
        VirtualMCU(fw / "crash.elf") as mcu,
    ):
        mcu.wait(timeout=60)
    assert e.value.code == 1
    assert "\n" not in str(e.value)
    print(f"\n{e.value}")


def test_crash_surfaces_when_the_block_ends(fw: Path) -> None:
    with pytest.raises(RunError, match="crashed"), VirtualMCU(fw / "crash.elf") as mcu:
        wait_for(lambda: not mcu.running, "the firmware to crash")


def test_halt_is_a_run_error(fw: Path) -> None:
    # it may halt before start() returns, or after: the error is the same
    with pytest.raises(RunError, match="halted: sleep with interrupts disabled"):  # noqa: PT012
        mcu = VirtualMCU(fw / "halt.elf").start()
        mcu.wait(timeout=60)


def test_missing_elf_is_a_user_error(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="ELF not found") as e:
        VirtualMCU(tmp_path / "nope.elf").start()
    assert e.value.code == 2


def test_default_elf_not_built(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(vmcu, "DEFAULT_ELF", tmp_path / "firmware/build/avr/hil_fw.elf")
    code, line = run_command(vmcu_cmd.register, ["vmcu"])
    assert code == 2
    assert "firmware is not built" in line and "make -C firmware" in line
    print(f"\n{line}")


@pytest.mark.parametrize(
    ("elf", "match"),
    [("tiny85.elf", "built for attiny85, not for atmega328p"), ("m2560.elf", "avr6")],
)
def test_wrong_mcu_is_a_user_error(fw: Path, elf: str, match: str) -> None:
    with pytest.raises(UserError, match=match) as e:
        VirtualMCU(fw / elf).start()
    assert e.value.code == 2 and not isinstance(e.value, RunError)
    print(f"\n{e.value}")


def test_not_an_elf_is_a_user_error(tmp_path: Path) -> None:
    bad = tmp_path / "fw.elf"
    bad.write_text("hello\n")
    with pytest.raises(UserError, match="not an ELF file"):
        VirtualMCU(bad).start()


def test_elf_without_mmcu_uses_the_board(fw: Path) -> None:
    with VirtualMCU(fw / "nommcu.elf") as mcu, open_port(mcu.port) as ser:
        assert roundtrip(ser, b"abc") == b"abc"


def test_sigterm_exits_cleanly_with_the_report(fw: Path) -> None:
    mcu = VirtualMCU(fw / "ticks.elf", pacing="realtime").start()
    with open_port(mcu.port) as ser:  # 0.15 s of its own time: over 0.1 s of cycles and wall
        wait_for(lambda: ticks(ser) >= 150, "150 ticks of the firmware")
    rep = mcu.stop()
    assert mcu.returncode == 128 + signal.SIGTERM and mcu.stopped_by == signal.SIGTERM
    assert mcu.failure() is None
    assert rep is not None and rep.cycles > 0.1 * 16e6 and rep.wall_s > 0.1
    assert "stopped by signal 15" in mcu.output
    print(f"\n{rep.line}")


def test_reset_request(fw: Path) -> None:
    with VirtualMCU(fw / "ticks.elf") as mcu, open_port(mcu.port) as ser:
        before = [ticks(ser) for _ in range(6)][-1]
        mcu.reset()  # a signal to hil-vmcu: it takes effect when hil-vmcu gets to it
        wait_for(lambda: ticks(ser) <= 11, "the ticks to start again from 0")
    assert before >= 50, before


def test_vcd_trace(fw: Path, tmp_path: Path) -> None:
    vcd = tmp_path / "trace.vcd"
    with VirtualMCU(fw / "echo.elf", vcd=vcd) as mcu, open_port(mcu.port) as ser:
        assert roundtrip(ser, b"\x5a\xa5") == b"\x5a\xa5"
    text = vcd.read_text()
    assert "uart0_tx" in text and "uart0_rx" in text
    assert "b1011010 " in text or "b01011010 " in text  # 0x5a went through


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rsp(gdb: socket.socket, body: str, reply: bool = True) -> str:
    """Send one GDB remote-protocol packet; what comes back: the '+' ack, then (``reply``)
    the whole answer packet, up to its checksum."""
    gdb.sendall(f"${body}#{sum(body.encode()) & 0xFF:02x}".encode())
    got = b""
    while not got.startswith(b"+") or (reply and not re.search(rb"#[0-9a-f]{2}$", got)):
        chunk = gdb.recv(256)
        assert chunk, f"the GDB server closed the connection after {got!r}"
        got += chunk
    return got.decode()


def test_gdb_server(fw: Path) -> None:
    port = _free_port()
    with VirtualMCU(fw / "echo.elf", gdb_port=port) as mcu:
        assert mcu.gdb_address == f"127.0.0.1:{port}"
        with socket.create_connection(("127.0.0.1", port), timeout=30) as gdb:
            assert re.search(r"\$[TS]05", _rsp(gdb, "?"))
            _rsp(gdb, "c", reply=False)  # halted until gdb says continue
            with open_port(mcu.port) as ser:
                assert roundtrip(ser, b"gdb") == b"gdb"
        mcu.check()


def _start_cli(root: Path, *args: str) -> subprocess.Popen[str]:
    """``hil-bench vmcu ARGS`` as a user starts it (its output on pipes)."""
    return subprocess.Popen(
        [sys.executable, "-m", "hil_bench", "vmcu", *args],
        cwd=root,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _child_pid(pid: int) -> int:
    """The one child process of ``pid`` (hil-bench vmcu's hil-vmcu)."""
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    assert len(children) == 1, children
    return int(children[0])


@pytest.mark.parametrize(
    ("sig", "to"),
    [
        (signal.SIGINT, "command"),
        (signal.SIGTERM, "command"),
        (signal.SIGHUP, "command"),
        (signal.SIGTERM, "hil-vmcu"),  # from outside, to the virtual MCU itself
    ],
)
def test_cli_vmcu_stopped_by_a_signal_says_so_and_exits_128_plus_n(
    fw: Path, tmp_path: Path, root: Path, sig: signal.Signals, to: str
) -> None:
    """README's exit codes hold for hil-bench vmcu: 130 for SIGINT, 128 + n for signal n,
    with a last line that names the signal, the report before it and the link removed."""
    link = tmp_path / "vmcu-tty"
    proc = _start_cli(root, "--elf", str(fw / "echo.elf"), "--link", str(link),
                      "--baud", "250000")
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == str(link)
        with open_port(str(link)) as ser:
            assert roundtrip(ser, b"cli") == b"cli"
        os.kill(proc.pid if to == "command" else _child_pid(proc.pid), sig)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = err.strip().splitlines()
    assert proc.returncode == 128 + sig, err
    assert lines[-1] == f"hil-bench vmcu: stopped by signal {int(sig)} ({sig.name})", err
    assert "ran " in lines[-2] and "cycles" in lines[-2]
    assert "Traceback" not in err and not link.exists()
    print(f"\n{to} {sig.name}: exit {proc.returncode}, {lines[-1]}")


# The test firmware's UART: echo.elf at 250,000 baud (UBRR0 3), echo115k.elf "at 115,200"
# but with UBRR0 = 16 MHz / 16 / 115200 - 1 truncated to 7: 125,000 baud, 8.5 % off.
WRONG_RATE = "firmware's UART runs at {fw} baud (UBRR0={ubrr}, U2X0=0), the bench at {bench}: " \
             "rebuild it for {bench} or give --baud {fw}"


@pytest.mark.parametrize(("elf", "baud", "fw_baud", "ubrr"), [
    ("echo.elf", 500000, 250000, 3),
    ("echo115k.elf", 115200, 125000, 7),
])
def test_firmware_at_another_uart_rate_than_baud_is_refused(
        fw: Path, elf: str, baud: int, fw_baud: int, ubrr: int) -> None:
    """The emulated UART moves bytes whatever the rates: --baud makes the virtual MCU
    compare the firmware's UBRR0/U2X0 with the link's rate and refuse (exit 2) at the
    first byte, with one line naming both rates and both fixes."""
    want = WRONG_RATE.format(fw=fw_baud, ubrr=ubrr, bench=baud)
    mcu = VirtualMCU(fw / elf, baud=baud)
    with pytest.raises(UserError) as e, mcu, open_port(mcu.port) as ser:
        ser.write(b"x")
        assert mcu.exited(timeout=20), "the virtual MCU ran on at the wrong rate"
    assert mcu.returncode == vmcu.EXIT_USAGE and not isinstance(e.value, RunError)
    assert str(e.value) == f"virtual MCU: {want}"
    assert f"hil-vmcu: error: {want}" in mcu.output  # hil-vmcu itself logs it
    print(f"\n{e.value}")


def test_run_refuses_an_elf_at_another_rate_before_the_run(fw: Path, tmp_path: Path) -> None:
    """hil_bench.run(elf=...) with the bench at 500,000 and the ELF's UART at 250,000:
    refused at the handshake with the virtual MCU's line, exit 2, nothing written."""
    import hil_bench

    t0 = time.monotonic()
    with pytest.raises(UserError) as e:
        hil_bench.run("paper-delay2", target="vmcu", elf=fw / "echo.elf", baud=500000,
                      duration=1.0, out=tmp_path / "run", rerun=False)
    assert e.value.code == 2 and not isinstance(e.value, RunError)
    assert str(e.value) == "virtual MCU: " + WRONG_RATE.format(fw=250000, ubrr=3, bench=500000)
    assert not (tmp_path / "run").exists()
    print(f"\nrefused after {time.monotonic() - t0:.2f} s: {e.value}")


def test_realtime_reports_falling_behind_at_once(fw: Path) -> None:
    """Stopped for 30 ms (SIGSTOP, as a busy machine does to it), the realtime virtual MCU
    says it fell behind as soon as it has caught up, with the wall times (the bench's
    perf_counter clock), not only past 250 ms: a late reply can be laid at its door."""
    with VirtualMCU(fw / "ticks.elf", pacing="realtime") as mcu, open_port(mcu.port) as ser:
        assert roundtrip(ser, b"a") == b"a"
        t0 = time.perf_counter()
        os.kill(mcu.pid, signal.SIGSTOP)
        time.sleep(0.03)  # the stall itself
        os.kill(mcu.pid, signal.SIGCONT)
        assert roundtrip(ser, b"b") == b"b"
        deadline = time.monotonic() + 10
        while mcu.behind_ms(t0, time.perf_counter()) < 25 and time.monotonic() < deadline:
            assert roundtrip(ser, b"c") == b"c"  # it reports once back within 1 ms
        t1 = time.perf_counter()
    print(f"\nbehind: {list(mcu.behind)}")
    assert mcu.behind_ms(t0, t1) >= 25
    start, end, _ = max(mcu.behind, key=lambda e: e[2])
    assert t0 - 0.01 <= start and end <= t1


def test_firmware_at_the_rate_of_baud_runs(fw: Path) -> None:
    with VirtualMCU(fw / "echo.elf", baud=250000) as mcu, open_port(mcu.port) as ser:
        assert roundtrip(ser, b"same rate") == b"same rate"
        mcu.check()
    assert mcu.stopped_by == signal.SIGTERM and "at 250000 baud" in mcu.report.line


def test_cli_vmcu_checks_the_uart_against_the_bench_default(
        fw: Path, tmp_path: Path, root: Path) -> None:
    """hil-bench vmcu --elf E (--baud defaults to the bench's 500,000, what hil-bench run
    --port uses): a firmware at 250,000 is refused at its first byte, one line, exit 2."""
    link = tmp_path / "tty"
    proc = _start_cli(root, "--elf", str(fw / "echo.elf"), "--link", str(link))
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == str(link)
        with open_port(str(link)) as ser:
            ser.write(b"x")
            _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 2, err
    want = WRONG_RATE.format(fw=250000, ubrr=3, bench=500000)
    assert err.strip().splitlines()[-1] == f"hil-bench: error: virtual MCU: {want}", err
    assert "Traceback" not in err and not link.exists()


def test_cli_vmcu_baud_not_with_a_bootloader(root: Path) -> None:
    code, line = run_command(vmcu_cmd.register, ["vmcu", "--bootloader", "uno", "--baud",
                                                 "500000"])
    assert code == 2 and "--baud 500000: not with --bootloader" in line, line


def _tcp_listeners(port: int) -> list[str]:
    """The local addresses of the sockets listening on TCP ``port`` (IPv4 and IPv6), as
    /proc/net/tcp{,6} gives them (hex, e.g. 0100007F for 127.0.0.1)."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for row in Path(table).read_text().splitlines()[1:]:
            local, state = row.split()[1], row.split()[3]
            addr, hexport = local.split(":")
            if state == "0A" and int(hexport, 16) == port:  # 0A: LISTEN
                found.append(addr)
    return found


def _gdb_answers(elf: Path, port: int) -> str:
    """What a GDB client connected to 127.0.0.1:port gets: avr-gdb's view of the PC if
    avr-gdb is installed, else the answer to a raw remote-protocol '?' packet."""
    if shutil.which("avr-gdb"):
        res = subprocess.run(
            ["avr-gdb", "-nx", "-batch", "-ex", f"target remote 127.0.0.1:{port}",
             "-ex", "info registers pc", str(elf)],
            capture_output=True, text=True, timeout=60,
        )
        assert res.returncode == 0, res.stdout + res.stderr
        return res.stdout
    with socket.create_connection(("127.0.0.1", port), timeout=30) as gdb:
        return _rsp(gdb, "?")  # $?#3f


@pytest.mark.parametrize("host", [None, "127.0.0.2"])
def test_cli_gdb_server_listens_on_loopback_only(
    fw: Path, tmp_path: Path, root: Path, host: str | None
) -> None:
    """--gdb PORT: an unauthenticated debugger, so 127.0.0.1 only (not 0.0.0.0, as simavr
    binds it), or the one address --gdb-host gives; a GDB client gets its answer there."""
    port = _free_port()
    proc = _start_cli(root, "--elf", str(fw / "echo.elf"), "--link", str(tmp_path / "tty"),
                      "--gdb", str(port), *(["--gdb-host", host] if host else []))
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == str(tmp_path / "tty")  # after the bind
        listening = _tcp_listeners(port)
        want = socket.inet_aton(host or "127.0.0.1")[::-1].hex().upper()
        assert listening == [want], listening
        if host is None:
            answer = _gdb_answers(fw / "echo.elf", port)
            assert "pc" in answer or "$T05" in answer or "$S05" in answer, answer
            print(f"\nlistening on {listening}; gdb: {answer.strip()}")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert f"GDB server on {host or '127.0.0.1'}:{port}," in err


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--gdb-host", "127.0.0.1"], "--gdb-host needs --gdb PORT"),
        (["--gdb", "PORT", "--gdb-host", "no.such.host.invalid"],
         "bad --gdb-host 'no.such.host.invalid'"),
        (["--gdb", "PORT", "--gdb-host", "192.0.2.1"], "cannot start the GDB server on 192.0.2.1"),
    ],
)
def test_cli_bad_gdb_host_is_one_line_exit_2(
    fw: Path, tmp_path: Path, root: Path, args: list[str], match: str
) -> None:
    args = [str(_free_port()) if a == "PORT" else a for a in args]
    proc = _start_cli(root, "--elf", str(fw / "echo.elf"), "--link", str(tmp_path / "tty"),
                      *args)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    assert match in err.strip().splitlines()[-1] and "Traceback" not in err, err
    assert out == "" and not (tmp_path / "tty").exists()
    print(f"\n{err.strip().splitlines()[-1]}")


def test_pty_is_raw_before_any_client_sets_it(fw: Path) -> None:
    import termios

    with VirtualMCU(fw / "echo.elf") as mcu:
        fd = os.open(mcu.port, os.O_RDWR | os.O_NOCTTY)
        try:
            iflag, oflag, _, lflag, *_ = termios.tcgetattr(fd)
            assert not lflag & (termios.ECHO | termios.ICANON | termios.ISIG)
            assert not oflag & termios.OPOST and not iflag & (termios.ICRNL | termios.IXON)
            os.write(fd, b"\r\n\x03\x00")
            got = b""
            deadline = time.monotonic() + 3
            while len(got) < 4 and time.monotonic() < deadline:
                got += os.read(fd, 16)
            assert got == b"\r\n\x03\x00"  # no translation, no signals
        finally:
            os.close(fd)


def test_reset_on_open_like_a_board(fw: Path) -> None:
    with VirtualMCU(fw / "ticks.elf", reset_on_open=True) as mcu:
        with open_port(mcu.port) as ser:
            first = [ticks(ser) for _ in range(6)][-1]

        def reopened() -> int:
            with open_port(mcu.port) as ser:
                return ticks(ser)

        # hil-vmcu sees the close, then the next open resets the MCU
        wait_for(lambda: reopened() <= 11, "a reset on opening the port again")
    assert first >= 40, first


def test_profile_gives_each_stage_the_cycles_up_to_the_next_mark(fw: Path) -> None:
    """--profile: the ticks firmware's 'M' writes stages 1, 2, 1, 0 to GPIOR0 with exact
    delays of 1000, 3000 and 500 cycles between them, interrupts off (sim/testfw); each stage
    gets its delays plus its marks (1-2 cycles each), a stage marked twice both of its."""
    with tempfile.TemporaryDirectory(prefix="hil-test-profile-") as tmp:
        path = Path(tmp) / "profile.txt"
        with VirtualMCU(fw / "ticks.elf", profile=path) as mcu, open_port(mcu.port) as ser:
            for _ in range(3):
                assert roundtrip(ser, b"M") == b"M"
        steps = vmcu.read_profile(path)
        summary = [ln for ln in path.read_text().splitlines() if ln.startswith("# total")]
    assert mcu.stopped_by == signal.SIGTERM and not mcu.running
    assert len(steps) == 3 and steps[0].start_cycle < steps[1].start_cycle < steps[2].start_cycle
    for s in steps:
        assert set(s.stages) == {1, 2}, s
        assert 1502 <= s.stages[1] <= 1506 and 3001 <= s.stages[2] <= 3003, s
        assert s.total == s.stages[1] + s.stages[2]
    assert len(summary) == 1 and summary[0].split()[2] == "3"  # "# total STEPS MEAN MIN MAX"
    print(f"\nprofile of 'M': {steps[0]}")


def test_profile_to_an_unwritable_path_is_a_user_error(fw: Path, tmp_path: Path) -> None:
    with pytest.raises(UserError, match="cannot write the profile") as e:
        VirtualMCU(fw / "echo.elf", profile=tmp_path / "no-such-dir" / "p.txt").start()
    assert e.value.code == 2


STREAM_FRAME = b"\x05abcd\x00"  # sim/testfw/testfw.c, -DSTREAM


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_client_that_opens_mid_frame_sees_whole_frames(fw: Path, mode: str) -> None:
    """The firmware sends frames back to back from reset on, so the port opens in the
    middle of one; the rest of that frame is dropped, not handed over as a bad frame."""
    with VirtualMCU(fw / "stream.elf", pacing=mode) as mcu:
        for _ in range(6):
            with open_port(mcu.port) as ser:
                got = ser.read(4 * len(STREAM_FRAME))
            assert got.startswith(STREAM_FRAME), got
            whole = len(got) - len(got) % len(STREAM_FRAME)
            assert got[:whole] == STREAM_FRAME * (whole // len(STREAM_FRAME)), got
