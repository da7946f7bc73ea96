"""The reliability campaign (docs/reliability.md): link faults, link loss, a dying MCU, bad
input on both sides. Every case runs the real firmware in the virtual MCU and checks its
expected outcome."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from waits import wait_for, wait_for_rows

from hil_bench.api import run_config
from hil_bench.config import load_run
from hil_bench.link import FaultConfig, Flag, Hello, Link, PtyPair, Sensor, Status, open_transport
from hil_bench.link.protocol import ErrorCode, StreamDecoder, encode_frame
from hil_bench.plant import Plant
from hil_bench.records import load_arrays
from hil_bench.viz.rerun_log import count_rows
from hil_bench.vmcu import VirtualMCU

ELF = Path(__file__).resolve().parent.parent / "firmware" / "build" / "avr" / "hil_fw.elf"


# A loaded host that stalls for several periods changes every count below: such a run did
# not test the faults; run again. The evidence: a step that started 40 ms late, the MCU's
# failsafe (50 ms without a frame; also between the last sample and STOP, when its STATUS
# passes for STOP's answer and misses the STOP frame), or a burst that overran its receive
# buffer. (A lost STOP would be a TIMEOUT too: these specs' seeds lose none.)
STALL_TRIES = 5
STALL_US = 40_000


def host_stalled(s: dict[str, Any]) -> bool:
    late = (s["lateness_us"]["max"] or 0.0) >= STALL_US
    error = (s["mcu_status"] or {}).get("error")
    return late or s["failsafe_events"] > 0 or error in (ErrorCode.TIMEOUT, ErrorCode.RX_OVERRUN)


def faulty_run(tmp_path: Path, spec: str, duration: float = 3.0) -> dict[str, Any]:
    run = load_run("paper-delay2", duration_s=duration)
    for i in range(STALL_TRIES):
        s = run_config(run, target="vmcu", faults=FaultConfig.parse(spec),
                       out=tmp_path / f"run{i}").summary
        print(f"\n{spec}: fell {s['fell']}, misses {s['deadline_misses']}, latest step "
              f"{(s['lateness_us']['max'] or 0) / 1e3:.0f} ms, injected "
              f"{s['faults']}, bench saw crc {s['crc_errors']} framing {s['framing_errors']} "
              f"gaps {s['dropped_frames']} dup {s['duplicate_frames']}; MCU {s['mcu_status']}")
        if not host_stalled(s):
            return s
    pytest.fail(f"{spec}: the host stalled in each of {STALL_TRIES} real-time runs (see their "
                "lines above)")


def test_dropped_frames_are_counted_on_both_ends(tmp_path):
    s = faulty_run(tmp_path, "drop=0.01,seed=1")
    tx, rx, mcu = s["faults"]["faults_tx"], s["faults"]["faults_rx"], s["mcu_status"]
    assert s["completed"] and not s["fell"]
    assert s["dropped_frames"] == rx["dropped"]  # every lost reply is a sequence gap
    assert mcu["frames_ok"] == tx["frames"] - tx["dropped"]  # the MCU got all the others
    assert mcu["crc_errors"] == mcu["framing_errors"] == 0


def test_corrupt_frames_are_never_accepted(tmp_path):
    s = faulty_run(tmp_path, "corrupt=0.002,seed=3")
    tx, rx, mcu = s["faults"]["faults_tx"], s["faults"]["faults_rx"], s["mcu_status"]
    assert tx["corrupted"] > 0 and rx["corrupted"] > 0
    # The firmware accepted exactly the intact frames: no corrupted SENSOR was acted on.
    assert mcu["frames_ok"] == tx["frames"] - tx["corrupted"]
    mcu_errors = mcu["crc_errors"] + mcu["framing_errors"] + mcu["unknown_types"]
    assert tx["corrupted"] <= mcu_errors <= 2 * tx["corrupted"]
    # A flipped byte that becomes 0x00 splits a frame in two: between one and two errors each;
    # the bench stops reading after STOP's answer, so a frame or two may still be in flight
    assert rx["corrupted"] - 2 <= s["crc_errors"] + s["framing_errors"] <= 2 * rx["corrupted"]
    assert s["completed"]


def test_duplicated_frames_do_not_step_the_controller_twice(tmp_path):
    s = faulty_run(tmp_path, "dup=0.05,seed=4")
    tx, rx, mcu = s["faults"]["faults_tx"], s["faults"]["faults_rx"], s["mcu_status"]
    assert tx["duplicated"] > 0 and rx["duplicated"] > 0
    assert mcu["frames_ok"] == tx["frames"] + tx["duplicated"]
    assert s["duplicate_frames"] >= rx["duplicated"]  # and the answers to repeated SENSORs
    assert s["completed"] and not s["fell"]


def test_delay_spikes_cost_deadlines_not_frames(tmp_path):
    s = faulty_run(tmp_path, "delay=0.03:30,dir=tx,seed=5")  # 3 % of SENSORs 3 periods late
    tx, mcu = s["faults"]["faults_tx"], s["mcu_status"]
    assert tx["delayed"] > 0
    assert mcu["frames_ok"] == tx["frames"]  # nothing lost, only late
    assert s["deadline_misses"] >= tx["delayed"]
    assert s["completed"] and not s["fell"]


def test_garbage_bursts_are_each_one_counted_error(tmp_path):
    s = faulty_run(tmp_path, "garbage=0.05:16,seed=6")
    tx, rx, mcu = s["faults"]["faults_tx"], s["faults"]["faults_rx"], s["mcu_status"]
    assert tx["garbage_bursts"] > 0 and rx["garbage_bursts"] > 0
    assert mcu["crc_errors"] + mcu["framing_errors"] + mcu["unknown_types"] == tx["garbage_bursts"]
    assert s["crc_errors"] + s["framing_errors"] == rx["garbage_bursts"]
    assert mcu["frames_ok"] == tx["frames"]
    assert s["completed"] and not s["fell"]


class _Blackout:
    """A transport that loses everything the bench sends during [t0, t1) (a cable pulled)."""

    def __init__(self, inner: Any, t0: float, t1: float) -> None:
        self.inner, self.t0, self.t1 = inner, t0, t1
        self.start = time.perf_counter()
        self.lost = 0

    def write(self, data: bytes) -> int:
        now = time.perf_counter() - self.start
        if self.t0 <= now < self.t1:
            self.lost += 1
            return len(data)
        return self.inner.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def test_link_loss_of_200_ms_engages_the_failsafe_and_control_resumes(tmp_path):
    run = load_run("paper-delay2", duration_s=4.0)
    out = tmp_path / "run"
    holder: dict[str, _Blackout] = {}

    def wrap(transport: Any) -> _Blackout:
        holder["t"] = _Blackout(transport, 1.5, 1.7)
        return holder["t"]

    s = run_config(run, target="vmcu", out=out, wrap_transport=wrap).summary
    arr = load_arrays(out)
    print(f"\nblackout: {holder['t'].lost} frames lost, {s['deadline_misses']} misses, "
          f"{s['failsafe_events']} failsafe events, fell {s['fell']}")
    assert s["failsafe_events"] >= 1  # the MCU's own STATUS reached the bench
    assert 15 <= s["deadline_misses"] <= 25
    after = arr[arr["t"] > 2.0]
    answered = after[after["missed"] == 0]  # a stall of the test machine may cost a few
    assert len(answered) >= 0.95 * len(after)
    assert np.all(answered["flags"] & Flag.BALANCING)
    assert not s["fell"]


def test_a_killed_virtual_mcu_stops_the_run_with_exit_1_and_a_complete_directory(tmp_path, root):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hil_bench", "run", "--duration", "30",
                             "--quiet", "--out", str(out)], cwd=root, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    wait_for_rows(out, 51, proc)  # past the handshake, the loop runs
    res = subprocess.run(["pgrep", "-P", str(proc.pid), "hil-vmcu"], capture_output=True,
                         text=True)
    assert res.stdout.strip(), "no virtual MCU found"
    os.kill(int(res.stdout.split()[0]), signal.SIGKILL)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1, stderr
    lines = stderr.strip().splitlines()
    assert "Traceback" not in stderr and lines[-1].startswith("hil-bench: error: ")
    s = json.loads((out / "summary.json").read_text())
    assert not s["completed"] and s["error"]
    arr = load_arrays(out)
    assert len(arr) == s["steps"] > 50
    assert count_rows(out / "recording.rrd")["/pitch/plant"] == len(arr) + 1


@pytest.mark.parametrize("port, expect", [
    ("/dev/null", "cannot open serial port /dev/null"),
    ("REGULAR", "cannot open serial port"),
])
def test_a_port_that_is_not_a_serial_device_is_a_one_line_error(tmp_path, port, expect, run_cli):
    if port == "REGULAR":
        port = str(tmp_path / "plain.txt")
        Path(port).write_text("not a tty\n")
    res = run_cli("run", "--port", port, "--duration", "1", "--out", str(tmp_path / "run"))
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0]
    assert not (tmp_path / "run").exists()


def test_a_hello_with_the_wrong_protocol_version_is_refused(tmp_path, run_cli):
    """A stand-in MCU on a pty that speaks protocol version 99."""
    import threading

    with PtyPair() as pair:
        stop = threading.Event()

        def mcu() -> None:
            dec = StreamDecoder()
            while not stop.is_set():
                data = pair.peer.read_available(0.05)
                for ev in dec.feed(data):
                    if getattr(ev, "msg", None) is not None:
                        pair.peer.write(encode_frame(Hello(99, 1, 2, 16_000_000, 2), 0))

        th = threading.Thread(target=mcu, daemon=True)
        th.start()
        res = run_cli("run", "--port", pair.device, "--duration", "1", "--out",
                      str(tmp_path / "run"))
        stop.set()
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "protocol version 99" in lines[0]
    assert not (tmp_path / "run").exists()  # nothing that looks like a run


def test_random_bytes_at_line_rate_then_valid_frames(tmp_path, root):
    """10 s of random bytes at the 500,000-baud line rate, then SENSOR frames: the firmware answers
    the first valid frame within a period, and counts exactly one error per garbage
    segment (0x00-delimited)."""
    subprocess.run(["make", "-s", "-C", str(root / "firmware"), "avr"], check=True)
    rng = np.random.default_rng(11)
    garbage = bytearray()
    with VirtualMCU(ELF, pacing="realtime") as mcu:
        port = open_transport(mcu.port, 500_000)
        link = Link(port)
        link.hello()
        before = link.status()
        t = time.perf_counter()
        for _ in range(500):  # 900 bytes every 20 ms: 90 % of the 50,000 bytes/s line rate,
            # so the pty does not queue a backlog that the first valid frame waits behind
            chunk = rng.integers(0, 256, 900, dtype=np.uint8).tobytes()
            port.write(chunk)
            garbage += chunk
            t += 0.02
            time.sleep(max(0.0, t - time.perf_counter()))
        port.write(b"\x00")  # end the last segment, as a valid frame's start would not
        garbage += b"\x00"
        time.sleep(0.05)
        f = Plant(load_run("paper-delay2")).sense()
        t0 = time.perf_counter()
        seq = link.send(Sensor(0, f.gyro, f.acc_x, f.acc_z, f.enc_l, f.enc_r))
        frame = link.recv(0.5)
        while frame is not None and getattr(frame.msg, "echo_seq", None) != seq:
            frame = link.recv(0.5)
        rtt = time.perf_counter() - t0
        after = link.status()
    segments = [s for s in bytes(garbage).split(b"\x00")[:-1] if s]
    errors = sum(getattr(after, k) - getattr(before, k)
                 for k in ("crc_errors", "framing_errors", "unknown_types"))
    print(f"\n{len(garbage):,} random bytes, {len(segments)} segments; MCU counted {errors} "
          f"errors; first valid SENSOR answered in {rtt * 1e3:.1f} ms")
    assert frame is not None and rtt < 0.010
    assert errors == len(segments)
    assert isinstance(after, Status) and after.error in (0, 3)  # no RX overrun


def _listening(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} give them) listening on TCP ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as fh:
            for line in fh.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                addr, p = local.rsplit(":", 1)
                if state == "0A" and int(p, 16) == port:
                    found.add(addr)
    return found


def test_serve_listens_on_loopback_only(tmp_path, root):
    from hil_bench.viz.rerun_log import LiveViewer

    proc = subprocess.Popen([sys.executable, "-m", "hil_bench", "run", "--serve", "--mode",
                             "lockstep", "--duration", "600", "--quiet", "--out",  # until ^C
                             str(tmp_path / "run")], cwd=root, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        seen = wait_for(lambda: _listening(LiveViewer.GRPC_PORT)
                        | _listening(LiveViewer.WEB_PORT), "the rerun servers to listen",
                        proc=proc)
        wait_for_rows(tmp_path / "run", 1, proc)  # the Ctrl-C comes once the run has begun
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    assert seen == {"0100007F"}, seen  # 127.0.0.1, nothing on 0.0.0.0 or other interfaces
    assert proc.returncode == 130, out + err
    wait_for(lambda: not (_listening(LiveViewer.GRPC_PORT) or _listening(LiveViewer.WEB_PORT)),
             "the web server the run started to be gone with it")


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (of its main thread, which starts them all here)."""
    with open(f"/proc/{pid}/task/{pid}/children") as fh:
        children = [int(c) for c in fh.read().split()]
    return children + [d for c in children for d in _descendants(c)]


def test_serve_s_servers_die_with_a_killed_run_and_a_busy_port_is_refused(tmp_path, root):
    """SIGKILL of `run --serve` left rerun's servers (ppid 1) on both ports, and the next
    `run --serve` streamed silently into them, exit 0. Now the servers die with the run;
    a run refuses ports it did not take, unless --connect asks to stream there."""
    from hil_bench.viz.rerun_log import LiveViewer

    ports = (LiveViewer.GRPC_PORT, LiveViewer.WEB_PORT)
    assert not any(_listening(p) for p in ports), "a rerun viewer is already running here"
    tmp = tmp_path / "tmp"  # what the killed run cannot clean up (its virtual MCU's link)
    tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "hil_bench", "run", "--serve", "--mode",
                             "lockstep", "--duration", "600", "--quiet", "--out",
                             str(tmp_path / "first")], cwd=root, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "TMPDIR": str(tmp)})
    servers: list[int] = []
    try:
        wait_for(lambda: all(_listening(p) for p in ports), "the run's rerun servers", proc=proc)
        servers = _descendants(proc.pid)
        second = subprocess.run([sys.executable, "-m", "hil_bench", "run", "--serve", "--mode",
                                 "lockstep", "--duration", "1", "--quiet", "--out",
                                 str(tmp_path / "second")], cwd=root, capture_output=True,
                                text=True, timeout=120)
        assert second.returncode == 2 and len(second.stderr.strip().splitlines()) == 1
        assert f"port {LiveViewer.GRPC_PORT} (127.0.0.1) is in use" in second.stderr
        assert not (tmp_path / "second").exists()
        asked = subprocess.run([sys.executable, "-m", "hil_bench", "run", "--connect", "--mode",
                                "lockstep", "--duration", "0.5", "--quiet", "--out",
                                str(tmp_path / "third")], cwd=root, capture_output=True,
                               text=True, timeout=120)
        assert asked.returncode == 0, asked.stderr  # streamed into the first run's viewer
        proc.kill()
        proc.communicate(timeout=30)
        t_kill = time.monotonic()
        wait_for(lambda: not any(_listening(p) for p in ports),
                 "the servers to die with the killed run", timeout=10)
        print(f"\nports free {time.monotonic() - t_kill:.2f} s after SIGKILL")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        for pid in servers:  # should the servers have survived, they go now
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_connect_needs_a_viewer_and_one_that_goes_away_does_not_fail_the_run(tmp_path, root):
    """--connect streams into a viewer already running: none there is one line, exit 2;
    one that is closed mid-run costs the run nothing (it said the recording could not be
    written, exit 1, though the file had every row)."""
    import socket

    from hil_bench.viz.rerun_log import LiveViewer

    def free_port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    grpc = free_port()
    url = f"rerun+http://127.0.0.1:{grpc}/proxy"
    none = subprocess.run([sys.executable, "-m", "hil_bench", "run", "--connect", url,
                           "--duration", "1", "--out", str(tmp_path / "none")], cwd=root,
                          capture_output=True, text=True, timeout=60)
    assert none.returncode == 2 and len(none.stderr.strip().splitlines()) == 1, none.stderr
    assert f"--connect {url}: no viewer listens at 127.0.0.1:{grpc}" in none.stderr
    assert not (tmp_path / "none").exists()
    viewer = subprocess.Popen([LiveViewer.executable(), "--port", str(grpc), "--bind",
                               "127.0.0.1", "--serve-web", "--web-viewer-port", str(free_port())],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out = tmp_path / "r"
    proc = None
    try:
        wait_for(lambda: _listening(grpc), "the viewer's gRPC port", proc=viewer)
        proc = subprocess.Popen([sys.executable, "-m", "hil_bench", "run", "--connect", url,
                                 "--mode", "lockstep", "--duration", "600", "--quiet", "--out",
                                 str(out)], cwd=root, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        wait_for_rows(out, 100, proc)
        viewer.kill()  # the user closed it
        viewer.wait()
        wait_for_rows(out, len(load_arrays(out)) + 100, proc)  # the run goes on without it
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        for p in (proc, viewer):
            if p is not None and p.poll() is None:
                p.kill()
                p.communicate()
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == [f"hil-bench: warning: the rerun viewer at {url} went "
                                        "away during the run; the recording file is complete"]
    s = json.loads((out / "summary.json").read_text())
    assert s["error"] is None and s["stopped_by"]
    assert count_rows(out / "recording.rrd")["/pitch/plant"] == s["steps"] + 1
