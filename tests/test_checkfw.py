"""``hil-bench check-fw``: the conformance suite against real firmware in the real virtual MCU
(simavr, real time, over a real pty): ours as the bench builds it, the smallest firmware of
the protocol (tests/checkfw_fw/tinyfw.c) and its variants that each break one rule, and the
virtual MCU's echo firmware, which speaks no protocol at all."""

from __future__ import annotations

import math
import shutil
import signal
import subprocess
import sys
import termios
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from hil_bench.checkfw import Suite, open_suite
from hil_bench.config import load_run
from hil_bench.link import (
    Flag,
    Frame,
    Hello,
    HelloRequest,
    PtyPair,
    StreamDecoder,
)
from hil_bench.link.protocol import encode_frame
from hil_bench.paths import FIRMWARE_DIR
from hil_bench.runner.targets import firmware_for
from hil_bench.vmcu import VirtualMCU

TINY = Path(__file__).parent / "checkfw_fw" / "tinyfw.c"
CHECKS = list(Suite.CHECKS)
# What each variant of tinyfw.c breaks: exactly these checks must fail.
VARIANTS = {
    "": set(),
    "NO_BOOT_HELLO": {"hello-boot"},
    "STEP_ON_REPEAT": {"repeated-sensor"},
    "NO_FAILSAFE": {"failsafe"},
    "IGNORE_STOP": {"golden-frames", "stop"},  # the vectors hold a STOP too
}


@pytest.fixture(scope="module")
def own_elf() -> Path:
    """Our firmware, built for paper-delay2 as `hil-bench run` builds it."""
    return firmware_for(load_run("paper-delay2"), 500_000)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """tinyfw.c built once per variant (avr-gcc, the bench's C codec beside it)."""
    if shutil.which("avr-gcc") is None:
        pytest.skip("avr-gcc not installed")
    out = tmp_path_factory.mktemp("tinyfw")
    elfs = {}
    for v in VARIANTS:
        elf = out / f"tiny-{v or 'ok'}.elf"
        cmd = ["avr-gcc", "-mmcu=atmega328p", "-DF_CPU=16000000UL", "-Os", "-std=gnu99",
               "-Wall", "-Wextra", "-Werror", *([f"-D{v}"] if v else []),
               f"-I{FIRMWARE_DIR / 'core'}", str(TINY), str(FIRMWARE_DIR / "core" / "hil_proto.c"),
               "-o", str(elf)]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        elfs[v] = elf
    return elfs


def lines(stdout: str) -> dict[str, tuple[str, str]]:
    """The check lines by check name: (outcome, detail)."""
    out = {}
    for ln in stdout.splitlines():
        head, _, detail = ln.partition(": ")
        outcome, _, name = head.partition(" ")
        if outcome in ("PASS", "FAIL", "SKIP"):
            out[name] = (outcome, detail)
    return out


def loaded_host_skip(name: str, outcome: str, detail: str) -> bool:
    """The SKIPs a heavily loaded host may cause, with their reason: it stalled past the
    firmware's 50 ms timeout three tries over."""
    return outcome == "SKIP" and name in ("failsafe", "stop") and "host" in detail


def junit(path: Path) -> ET.Element:
    root = ET.parse(path).getroot()
    assert root.tag == "testsuite" and [c.get("name") for c in root.iter("testcase")] == CHECKS
    return root


def passed_every_check(res: subprocess.CompletedProcess) -> dict[str, tuple[str, str]]:
    """check-fw's lines, once every check is known to have passed (or been skipped for the
    loaded host's reasons); exit 0."""
    print("\n" + res.stdout)
    assert res.returncode == 0, res.stdout + res.stderr
    got = lines(res.stdout)
    assert list(got) == CHECKS
    for name, (outcome, detail) in got.items():
        assert outcome == "PASS" or loaded_host_skip(name, outcome, detail), (name, detail)
    return got


def test_our_firmware_passes_every_check(run_cli, own_elf, tmp_path):
    report = tmp_path / "check-fw.xml"
    res = run_cli("check-fw", str(own_elf), "--junit", str(report), timeout=180)
    got = passed_every_check(res)
    assert res.stdout.splitlines()[-1].startswith(f"check-fw: {len(CHECKS)} passed, 0 failed")
    root = junit(report)
    assert root.get("tests") == str(len(CHECKS)) and root.get("failures") == "0"
    assert "mode 2" in got["hello-request"][1]  # our HELLO: MPC + TDC, as built


def test_a_foreign_firmware_passes_every_check(run_cli, foreign_elf):
    """firmware/examples/pd_fw.c, a PD balancer written from docs/protocol.md alone: check-fw judges
    it by the protocol, not by our parameters."""
    got = passed_every_check(run_cli("check-fw", str(foreign_elf), timeout=180))
    assert "param hash 0x00000000" in got["hello-request"][1]  # its own: not ours faked


def test_our_firmware_on_a_port_passes_as_a_board_would(run_cli, own_elf):
    """--port: the same firmware in a virtual MCU the test starts, opened as a board that
    does not reset when its port opens: its boot HELLO went unheard, a SKIP that says so;
    every other check passes."""
    with VirtualMCU(own_elf, pacing="realtime") as mcu:
        res = run_cli("check-fw", "--port", mcu.port, timeout=180)
    print("\n" + res.stdout)
    assert res.returncode == 0, res.stdout + res.stderr
    got = lines(res.stdout)
    outcome, detail = got.pop("hello-boot")
    assert outcome == "SKIP" and "does not reset when its port opens" in detail, detail
    assert all(o == "PASS" or loaded_host_skip(n, o, d) for n, (o, d) in got.items()), got


@pytest.mark.parametrize("variant", list(VARIANTS), ids=lambda v: v or "conforming")
def test_each_broken_rule_fails_its_own_check(run_cli, tiny, variant, tmp_path):
    """The smallest conforming firmware passes everything (the checks are not our
    firmware's quirks); each variant fails exactly the check of the rule it breaks."""
    report = tmp_path / "r.xml"
    res = run_cli("check-fw", str(tiny[variant]), "--junit", str(report), timeout=180)
    print("\n" + res.stdout)
    got = lines(res.stdout)
    assert list(got) == CHECKS
    failed = {n for n, (o, _) in got.items() if o == "FAIL"}
    assert all(o != "SKIP" or loaded_host_skip(n, o, d) for n, (o, d) in got.items()), got
    assert failed == VARIANTS[variant], res.stdout
    assert res.returncode == (3 if failed else 0), res.stderr
    root = junit(report)
    assert root.get("failures") == str(len(failed))
    assert {c.get("name") for c in root.iter("testcase") if c.find("failure") is not None} \
        == failed


def test_a_firmware_that_speaks_no_protocol_fails_hello_and_skips_the_rest(run_cli, testfw,
                                                                           tmp_path):
    """The echo firmware sends back what it gets: no HELLO, so nothing else can be judged."""
    report = tmp_path / "echo.xml"
    res = run_cli("check-fw", str(testfw / "echo.elf"), "--baud", "250000", "--junit",
                  str(report), timeout=180)
    print("\n" + res.stdout)
    assert res.returncode == 3, res.stderr
    got = lines(res.stdout)
    assert [n for n, (o, _) in got.items() if o == "FAIL"] == ["hello-boot", "hello-request",
                                                              "baud"]
    assert all(o == "SKIP" and "no HELLO" in d for n, (o, d) in got.items()
               if n not in ("hello-boot", "hello-request", "baud"))
    assert "HELLO_REQ" in got["hello-request"][1]  # what came back instead: its own frames
    root = junit(report)
    assert (root.get("tests"), root.get("failures"), root.get("skipped")) == ("13", "3", "10")


@pytest.mark.parametrize(("argv", "message"), [
    (["/nonexistent/fw.elf"], "check-fw /nonexistent/fw.elf: file not found"),
    ([], "give a firmware ELF or --port DEV"),
    (["--port", "/dev/does-not-exist"], "serial port /dev/does-not-exist does not exist"),
    (["--port", "/dev/null"], "cannot open serial port /dev/null"),
    (["fw.elf", "--port", "/dev/null"], "give a firmware ELF or --port DEV"),
    (["--port", "/dev/null", "--baud", "0"], "--baud 0: must be a positive number"),
    (["--port", "/dev/null", "--junit", "/"], "--junit /: is a directory"),
])
def test_bad_usage_is_one_line_and_exit_2(run_cli, argv, message):
    res = run_cli("check-fw", *argv, timeout=60)
    assert res.returncode == 2, res.stdout + res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert res.stderr.startswith("hil-bench: error: ")
    assert message in res.stderr and "Traceback" not in res.stderr


def test_sigint_ends_the_suite_between_checks_with_the_report_so_far(testfw, tmp_path, root):
    """Ctrl-C: the check under way finishes (at most a few seconds), the JUnit report holds
    the checks done, exit 130."""
    report = tmp_path / "stopped.xml"
    proc = subprocess.Popen([sys.executable, "-m", "hil_bench", "check-fw",
                             str(testfw / "echo.elf"), "--baud", "250000", "--junit",
                             str(report)], cwd=root,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()  # the first check's line: the suite is under way
        assert first.startswith("FAIL hello-boot"), first
        proc.send_signal(signal.SIGINT)
        t = time.monotonic()
        out, err = proc.communicate(timeout=30)
        took = time.monotonic() - t
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 130, err
    assert took < 10 and "stopped by SIGINT" in out
    done = [c.get("name") for c in ET.parse(report).getroot().iter("testcase")]
    assert done and done == CHECKS[: len(done)] and len(done) < len(CHECKS)


def test_a_crashing_firmware_is_exit_1_with_the_virtual_mcus_line_and_a_junit_error(
        run_cli, testfw, tmp_path):
    report = tmp_path / "crash.xml"
    res = run_cli("check-fw", str(testfw / "crash.elf"), "--baud", "250000", "--junit",
                  str(report), timeout=120)
    assert res.returncode == 1, res.stdout + res.stderr
    (line,) = res.stderr.strip().splitlines()  # one line, no traceback
    assert line.startswith("hil-bench: error: virtual MCU: firmware crashed"), line
    root = ET.parse(report).getroot()
    assert root.get("errors") == "1"
    assert "firmware crashed" in root.find("testcase/error").get("message")


def test_an_elf_whose_uart_runs_at_another_rate_is_one_line_naming_both(run_cli, testfw):
    """The echo firmware's UART runs at 250,000 baud; check-fw at its default 500,000: the
    virtual MCU sees UBRR0/U2X0 and stops with the rate to give, exit 2."""
    res = run_cli("check-fw", str(testfw / "echo.elf"), timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert "firmware's UART runs at 250000 baud" in line and "give --baud 250000" in line


def test_a_board_at_another_rate_is_named_with_the_baud_to_give(run_cli):
    """A stand-in board on a pty pair whose UART runs at 115,200: it hears nothing at the
    given 500,000 (it answers only when the port is set to its rate, which the pty's master
    sees), so check-fw opens the port at the other rates and names the one it answers at."""
    with PtyPair() as pty:
        done = threading.Event()

        def board() -> None:
            dec, seq = StreamDecoder(), 0
            while not done.is_set():
                for ev in dec.feed(pty.peer.read_available(0.05)):
                    at_its_rate = termios.tcgetattr(pty.peer.fd)[4] == termios.B115200
                    if isinstance(ev, Frame) and isinstance(ev.msg, HelloRequest) \
                            and at_its_rate:
                        pty.peer.write(encode_frame(Hello(1, 7, 0, 16_000_000, 0), seq))
                        seq += 1

        thread = threading.Thread(target=board, daemon=True)
        thread.start()
        try:
            res = run_cli("check-fw", "--port", pty.device, timeout=120)
        finally:
            done.set()
            thread.join(5)
    print("\n" + res.stdout)
    assert res.returncode == 3, res.stdout + res.stderr
    got = lines(res.stdout)
    assert got["baud"] == ("FAIL", "no answer at 500000 baud; it answers at 115200: give "
                                   "--baud 115200, or build the firmware for 500000")
    assert got["hello-boot"][0] == "SKIP" and got["hello-request"][0] == "FAIL"


def test_the_suites_sensor_frames_do_not_upset_a_balancing_firmware(own_elf):
    """Every SENSOR the checks send comes from the plant, driven by the firmware's own
    answers: ours balances throughout the suite (but for the golden frames' answers, which
    are not the plant's), its estimate near upright, never a tilt cut-off; the plant stays
    up."""
    with open_suite(own_elf, None, 500_000) as (suite, alive):
        results = suite.run()
        alive()
    assert [r.outcome for r in results if r.outcome == "FAIL"] == []
    answers = suite.plant_answers
    assert len(answers) >= 25  # every check but golden-frames sends the plant's frames
    for a in answers:
        assert a.flags & Flag.BALANCING and not a.flags & Flag.TILT_CUTOFF, a
    worst = max(abs(a.pitch) for a in answers)
    print(f"\n{len(answers)} answers to the plant's SENSORs: max |pitch estimate| "
          f"{math.degrees(worst):.2f} deg, plant pitch now "
          f"{math.degrees(suite.plant.y[1]):.2f} deg")
    assert worst < math.radians(2) and not suite.plant.fell
