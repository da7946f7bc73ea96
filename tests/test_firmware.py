"""The real firmware ELF (avr-gcc) in the virtual MCU (simavr), over a real pty."""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from waits import wait_for

from hil_bench.api import run_config
from hil_bench.boards import FLASH_MAX, RAM_MAX
from hil_bench.config import load_run
from hil_bench.core import HMPC_STAGES, STAGES
from hil_bench.link import Actuate, Flag, Link, Sensor, Status, StatusRequest, open_transport
from hil_bench.link.protocol import PROTOCOL_VERSION, ErrorCode, encode_frame
from hil_bench.params import params_for_run, params_hash
from hil_bench.plant import Plant
from hil_bench.vmcu import VirtualMCU, read_profile

ELF = Path(__file__).resolve().parent.parent / "firmware" / "build" / "avr" / "hil_fw.elf"
BAUD = 500_000


@pytest.fixture(scope="module")
def firmware(root) -> str:
    res = subprocess.run(["make", "-s", "-C", str(root / "firmware"), "avr"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    return str(ELF)


def test_build_reports_size_against_the_limits(tmp_path, root):
    """By hand (make -C firmware, no variables given): the budgets come from
    hil_bench.boards all the same."""
    res = subprocess.run(["make", "-s", "-C", str(root / "firmware"), "avr",
                          f"AVR_BUILD={tmp_path}", "SCENARIO=paper-nodelay"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    # the horizon MPC's budgets: one image holds every mode
    m = re.search(rf"flash (\d+) / {FLASH_MAX} bytes, static RAM (\d+) / {RAM_MAX} bytes",
                  res.stdout)
    assert m, res.stdout
    flash, ram = int(m[1]), int(m[2])
    print(f"\nflash {flash} bytes, static RAM {ram} bytes")
    assert 4000 < flash <= FLASH_MAX and 100 < ram <= RAM_MAX
    assert (tmp_path / "hil_fw.hex").read_text().startswith(":")


@pytest.mark.parametrize("doc", ["docs/firmware.md", "docs/controller.md", "README.md"])
def test_the_budgets_the_docs_give_are_the_boards(root, doc):
    """The docs' tables give the budgets of hil_bench.boards (their home), not others."""
    text = (root / doc).read_text()
    assert f"{FLASH_MAX:,}" in text and f"{RAM_MAX:,}" in text


def test_build_through_hil_bench_needs_no_project_venv(tmp_path, root):
    """hil_bench.build runs make with PY = its own interpreter: a copy of the project
    without a .venv builds its firmware (firmware/Makefile used to run ../.venv/bin/python
    whoever called it: Error 127 wherever hil-bench was installed otherwise)."""
    copy = tmp_path / "project"
    for part in ("hil_bench", "config", "firmware"):
        shutil.copytree(root / part, copy / part,
                        ignore=shutil.ignore_patterns("build", "__pycache__"))
    assert not (copy / ".venv").exists()
    code = (
        "from pathlib import Path\n"
        "from hil_bench import paths\n"
        "from hil_bench.config import load_run\n"
        "from hil_bench.runner.targets import firmware_for\n"
        "assert paths.ROOT == Path.cwd(), paths.ROOT  # the copy's hil_bench\n"
        "print(firmware_for(load_run('paper-nodelay'), 500000))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=copy, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    elf = Path(res.stdout.strip().splitlines()[-1])
    assert elf.is_relative_to(copy / "firmware" / "build") and elf.stat().st_size > 0
    print(f"\nbuilt {elf.relative_to(copy)} with PY={sys.executable}")


def sensor_msg(k: int, f) -> Sensor:
    return Sensor(t_us=k * 10_000, gyro=f.gyro, acc_x=f.acc_x, acc_z=f.acc_z,
                  enc_l=f.enc_l, enc_r=f.enc_r)


def test_hello_after_boot_names_version_params_and_mode(firmware):
    run = load_run("paper-delay2")
    with VirtualMCU(firmware, pacing="lockstep") as mcu:
        link = Link(open_transport(mcu.port, BAUD))
        hello = link.hello()
    assert hello.version == PROTOCOL_VERSION
    assert hello.param_hash == params_hash(params_for_run(run))
    assert hello.mode == 2 and hello.f_cpu == 16_000_000
    assert hello.build_id != 0


def test_closed_loop_lockstep_round_trips_keep_the_vehicle_up(firmware):
    """SENSOR -> ACTUATE for 3 s of paper-delay2, the plant driven by the firmware."""
    run = load_run("paper-delay2", duration_s=3.0)
    plant = Plant(run)
    cycles = []
    with VirtualMCU(firmware, pacing="lockstep") as mcu:
        link = Link(open_transport(mcu.port, BAUD))
        link.hello()
        for k in range(run.steps):
            seq = link.send(sensor_msg(k, plant.sense()))
            frame = link.recv_type(Actuate, 2.0)
            assert frame is not None, f"no ACTUATE for sample {k}"
            a = frame.msg
            assert a.echo_seq == seq and a.flags & Flag.BALANCING
            cycles.append(a.cycles)
            plant.advance(a.duty_l, a.duty_r)
        status = link.status()
    assert not plant.fell
    assert status is not None and status.frames_ok >= run.steps
    assert status.crc_errors == status.framing_errors == 0
    assert 1000 < np.median(cycles) < 160_000  # a real measurement, inside the period
    assert 0 < status.stack_free < 2048
    print(f"\ncontrol step cycles: median {np.median(cycles):.0f}, max {max(cycles)}; "
          f"stack never used: {status.stack_free} bytes")


# What ACTUATE's Timer1 count adds to the marked step: the call, hil_ctrl_step's entry and
# exit, the two timer reads (~120 cycles together), Timer1's 8-cycle resolution, and an
# interrupt (the 1 ms tick: ~60 cycles) that lands outside the marks.
MARKS_TO_ACTUATE_MAX = 300


def test_cycle_profile_times_every_stage_of_the_real_control_step(firmware):
    """The production firmware's stage marks, timed by the virtual MCU's --profile over 2 s
    of paper-delay2 closed loop in lockstep: one profiled step per SENSOR, every stage in
    it with cycles of its own, and the stages add up to what the firmware's Timer1 reports
    in ACTUATE for the same step, less the call around them."""
    run = load_run("paper-delay2", duration_s=2.0)
    plant = Plant(run)
    cycles = []
    with tempfile.TemporaryDirectory(prefix="hil-test-profile-") as tmp:
        path = Path(tmp) / "profile.txt"
        with VirtualMCU(firmware, pacing="lockstep", profile=path) as mcu:
            link = Link(open_transport(mcu.port, BAUD))
            try:
                link.hello()
                for k in range(run.steps):
                    link.send(sensor_msg(k, plant.sense()))
                    a = link.recv_type(Actuate, 2.0).msg
                    cycles.append(a.cycles)
                    plant.advance(a.duty_l, a.duty_r)
            finally:
                link.close()
        steps = read_profile(path)
    assert mcu.stopped_by == signal.SIGTERM and not mcu.running and not Path(mcu.port).exists()
    assert not plant.fell and len(steps) == len(cycles) == run.steps
    stages = {v for k, v in STAGES.items() if k not in ("end", *HMPC_STAGES)}
    for s, c in zip(steps, cycles, strict=True):
        assert set(s.stages) == stages and min(s.stages.values()) > 0, s
        assert sum(s.stages.values()) == s.total
        assert 0 < c - s.total <= MARKS_TO_ACTUATE_MAX, (c, s)
    diff = [c - s.total for s, c in zip(steps, cycles, strict=True)]
    med = {k: int(np.median([s.stages[v] for s in steps])) for k, v in STAGES.items()
           if v in stages}
    print(f"\nstage medians {med}; ACTUATE - marked step {min(diff)}..{max(diff)} cycles")


def test_bench_firmware_prints_the_profile_for_both_predictors(tmp_path, run_cli):
    """`hil-bench bench --only firmware` profiles the step with predict_delay 0 and 2 and
    the horizon MPC, and prints the stage table; each further period of prediction adds one
    torque term; only the hmpc run has the QP's stages, and its step fits its budget."""
    from hil_bench.commands.bench import STAGE_LABELS

    res = run_cli("bench", "--only", "firmware", "--quick", "--out", str(tmp_path / "b"),
                  timeout=300)
    assert res.returncode == 0, res.stderr
    assert all(label in res.stdout for label in STAGE_LABELS.values()), res.stdout
    prof = json.loads((tmp_path / "b" / "bench.json").read_text())["firmware"]["profile"]
    assert set(prof) == {"0", "2", "hmpc+tdc"}
    for key, p in prof.items():
        assert 0 < p["actuate_minus_marked"]["min"] <= p["actuate_minus_marked"]["max"] \
            <= MARKS_TO_ACTUATE_MAX
        assert all((v["p50"] > 0) == (key == "hmpc+tdc" or name not in HMPC_STAGES)
                   for name, v in p["stages"].items())
    assert prof["hmpc+tdc"]["actuate"]["max"] <= 96_000
    pred = [prof[d]["stages"]["predictor"]["p50"] for d in ("0", "2")]
    assert 1.0 < pred[1] / pred[0] < 1.4  # the model at the estimate, and 2 torque terms
    print(f"\n{res.stdout.split('Cycle profile', 1)[1]}")


def test_firmware_duties_equal_the_host_build_on_a_recorded_sequence(firmware):
    """Open-loop replay of a SIL run's SENSOR frames: the firmware answers what the host build
    of the same core answered. The core keeps to IEEE basic operations (its own sine, cosine
    and arctangent series), so avr-libc and glibc give the same bits; a library function in
    the hot path would show here within a few hundred samples, because with the plant out
    of the loop the controller's own loops amplify any difference (docs/firmware.md)."""
    run = load_run("paper-delay2", duration_s=5.0)
    rec = run_config(run).arrays
    duty_diff, pitch_diff = [], []
    with VirtualMCU(firmware, pacing="lockstep") as mcu:
        link = Link(open_transport(mcu.port, BAUD))
        link.hello()
        for r in rec:
            link.send(Sensor(t_us=int(r["k"]) * 10_000, gyro=int(r["gyro"]),
                             acc_x=int(r["acc_x"]), acc_z=int(r["acc_z"]),
                             enc_l=int(r["enc_l"]), enc_r=int(r["enc_r"])))
            a = link.recv_type(Actuate, 2.0).msg
            duty_diff.append(abs(a.duty_l - int(r["duty_l"])))
            pitch_diff.append(abs(a.pitch - float(r["est_pitch"])))
    print(f"\nfirmware vs host over {len(rec)} samples: max |duty diff| {max(duty_diff)} LSB "
          f"(Q15), max |pitch estimate diff| {max(pitch_diff):.3g} rad")
    assert max(duty_diff) <= 2  # Q15 LSBs
    assert max(pitch_diff) < 1e-5


def test_garbage_and_corrupt_frames_are_counted_and_valid_frames_still_answered(firmware):
    plant = Plant(load_run("paper-delay2", duration_s=1.0))
    rng = np.random.default_rng(3)
    with VirtualMCU(firmware, pacing="lockstep") as mcu:
        port = open_transport(mcu.port, BAUD)
        link = Link(port)
        link.hello()
        crc_bad = garbage = 0
        for k in range(40):
            msg = sensor_msg(k, plant.sense())
            if k % 4 == 1:  # a frame with one flipped byte: CRC error
                bad = bytearray(encode_frame(msg, 1000 + k))
                bad[5] ^= 0x5A if bad[5] != 0x5A else 0x33  # never a new delimiter
                port.write(bytes(bad))
                crc_bad += 1
            if k % 4 == 3:  # random non-zero bytes then a delimiter: one framing error
                port.write(bytes(rng.integers(1, 256, 20, dtype=np.uint8)) + b"\x00")
                garbage += 1
            seq = link.send(msg)
            frame = link.recv_type(Actuate, 2.0)
            assert frame is not None and frame.msg.echo_seq == seq
            plant.advance(frame.msg.duty_l, frame.msg.duty_r)
        status = link.status()
    assert status.crc_errors + status.framing_errors + status.unknown_types == crc_bad + garbage
    assert status.frames_ok == 40 + 2  # the SENSORs, HELLO_REQ and STATUS_REQ


def test_stop_is_answered_by_its_own_status_with_a_failsafe_status_unread(firmware):
    """Real time: the firmware's failsafe STATUS (50 ms after the last SENSOR, unsolicited)
    may wait unread when the run sends STOP; STOP's answer is the STATUS that counts the
    STOP frame, not that one (the summary's MCU counters missed the STOP)."""
    from hil_bench.runner.endpoints import _stop_mcu

    plant = Plant(load_run("paper-delay2"))
    with VirtualMCU(firmware, pacing="realtime") as mcu:
        transport = open_transport(mcu.port, BAUD)
        link = Link(transport)
        link.hello()
        link.send(sensor_msg(0, plant.sense()))
        assert link.recv_type(Actuate, 1.0) is not None
        wait_for(lambda: transport.in_waiting > 0, "the failsafe's STATUS", timeout=30)
        status = _stop_mcu(link)
    assert status is not None and status.flags & Flag.FAILSAFE
    assert status.frames_ok == 3  # HELLO_REQ, SENSOR and STOP (the failsafe's: 2)


def test_failsafe_engages_within_50_ms_and_control_resumes(firmware):
    """Real time: frames at 100 Hz, then none for 200 ms, then again. The times are the MCU's
    own (STATUS uptime), so a stall of the test machine does not change them."""
    plant = Plant(load_run("paper-delay2", duration_s=5.0))
    with VirtualMCU(firmware, pacing="realtime") as mcu:
        link = Link(open_transport(mcu.port, BAUD))
        link.hello()

        def step(k: int, then_status: bool = False) -> Actuate:
            link.send(sensor_msg(k, plant.sense()))
            if then_status:  # right behind the SENSOR: its uptime dates the last sample
                link.send(StatusRequest())
            a = link.recv_type(Actuate, 1.0).msg
            plant.advance(a.duty_l, a.duty_r)
            return a

        t = time.perf_counter()
        for k in range(30):
            step(k)
            t += 0.01
            time.sleep(max(0.0, t - time.perf_counter()))
        step(30, then_status=True)
        before = link.recv_type(Status, 1.0).msg  # answers the STATUS_REQ
        fs = None
        while fs is None or not fs.flags & Flag.FAILSAFE or fs.uptime_ms <= before.uptime_ms:
            frame = link.recv_type(Status, 1.0)  # the failsafe's own STATUS, unsolicited
            assert frame is not None, "no failsafe STATUS"
            fs = frame.msg
        time.sleep(0.1)
        after = step(31)
    assert fs.error == ErrorCode.TIMEOUT
    elapsed = fs.uptime_ms - before.uptime_ms
    print(f"\nfailsafe engaged {elapsed} ms (emulated) after the last SENSOR")
    # 50 ms from the last SENSOR on the MCU's 1 ms tick; STATUS_REQ was answered ~4 ms
    # after that SENSOR (the control step ran first)
    assert 42 <= elapsed <= 50
    assert not after.flags & Flag.FAILSAFE and after.flags & Flag.BALANCING
    assert after.h_hat == 0.0  # a reset controller: no TDC history from before the gap


@pytest.mark.parametrize("board", ["uno", "nano-old"])
def test_flash_the_built_firmware_through_the_bootloader_then_hello(firmware, board, run_cli):
    """`hil-bench flash` writes and verifies the built HEX through avrdude and the board's
    real Arduino bootloader in the virtual MCU; after the reset the application says HELLO."""
    run = load_run("paper-delay2")
    with VirtualMCU(bootloader=board) as mcu:
        t = time.monotonic()
        res = run_cli("flash", "--board", board, "--port", mcu.port, timeout=120)
        t_flash = time.monotonic() - t
        assert res.returncode == 0, res.stderr
        link = Link(open_transport(mcu.port, BAUD))  # opening resets: bootloader, then app
        hello = link.hello(timeout=0.5, tries=10)
    assert hello.param_hash == params_hash(params_for_run(run))
    print(f"\n{board}: flashed {ELF.with_suffix('.hex').name} in {t_flash:.1f} s; "
          f"HELLO build 0x{hello.build_id:08x}")


def test_a_duplicated_sensor_frame_is_answered_again_without_a_second_step(firmware):
    """A link that duplicates frames must not make the controller step twice on one sample:
    the firmware answers the repeated SENSOR with the very same ACTUATE bytes."""
    run = load_run("paper-delay2", duration_s=1.0)
    rec = run_config(run).arrays
    with VirtualMCU(firmware, pacing="lockstep") as mcu:
        port = open_transport(mcu.port, BAUD)
        link = Link(port)
        link.hello()
        for i, r in enumerate(rec[:60]):
            msg = Sensor(t_us=int(r["k"]) * 10_000, gyro=int(r["gyro"]), acc_x=int(r["acc_x"]),
                         acc_z=int(r["acc_z"]), enc_l=int(r["enc_l"]), enc_r=int(r["enc_r"]))
            seq = link.send(msg)
            a = link.recv_type(Actuate, 2.0).msg
            if i % 7 == 3:  # the same frame once more, as a duplicating link would
                dups = link.stats().duplicates
                port.write(encode_frame(msg, seq))
                # its answer is the same frame again: the link drops it
                wait_for(lambda d=dups: link.recv(0.05) is None and link.stats().duplicates > d,
                         "the answer to the repeated SENSOR")
            assert a.echo_seq == seq and a.duty_l == int(r["duty_l"]), i
        stats = link.stats()
    assert stats.duplicates >= 8  # the repeated answers, recognised by their seq


def test_a_firmware_image_older_than_its_sources_is_not_current(tmp_path):
    """build_firmware skips make (and its code generator) only where make last found the
    image up to date (the stamp) after every source and generator file last changed, and
    only with its HEX (which a too-big image loses)."""
    import os
    import time

    from hil_bench.build import firmware_is_current

    stamp, hexf = tmp_path / "made", tmp_path / "hil_fw.hex"
    stamp.write_bytes(b"")
    future, past = time.time() + 3600, 1.0
    os.utime(stamp, (future, future))
    assert not firmware_is_current(tmp_path)  # no HEX
    hexf.write_bytes(b"x")
    assert firmware_is_current(tmp_path)
    os.utime(stamp, (past, past))  # before firmware/core/hil_core.c last changed
    assert not firmware_is_current(tmp_path)


def test_the_second_build_of_a_firmware_runs_no_make(monkeypatch):
    """After one build the same parameters and baud need no make at all."""
    import hil_bench.build as build
    from hil_bench.config import load_run
    from hil_bench.runner.targets import firmware_for

    run = load_run("paper-delay2")
    firmware_for(run, 500000)
    calls = []
    monkeypatch.setattr(build, "make", lambda *a, **k: calls.append(a))
    assert firmware_for(run, 500000).is_file() and not calls
