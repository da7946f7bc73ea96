"""A run as a rerun recording (.rrd): time series logged in batches, with a blueprint.

Rows come from the run's arrays (hil_bench.records); every ``flush`` sends the rows written
since the last one as columns (rr.send_columns), one call per series: about 0.1 ms per
series and batch, against ~40 us per row and series with one log call each.

The file is written without rerun's footer (its chunk manifest): the SDK keeps the manifest
in memory until the file closes, which grew a 30-minute run's bench process by ~30 MB an
hour, and a run that crashes has no footer anyway. rerun reads such files by scanning them.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import socket
import struct
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from hil_bench.errors import StorageError

# rerun warns on every footerless file sink; that is this module's choice, not news. Set
# before rerun is first imported; a RUST_LOG of the user's own wins.
# Its file writer's own errors (a full disk) are off too: RerunRecorder turns them into the
# run's one error line.
# So are its gRPC client's, about a viewer that went away: close() says it in one line.
os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=off,"
                                  "re_sdk::recording_stream=off,re_grpc_client::write=off")
log = logging.getLogger(__name__)

FLUSH_S = 10.0  # the longest close() waits for the SDK's writers (a loaded machine: seconds)
_ABANDONED: list[object] = []  # streams whose writer stopped answering (RerunRecorder._flush)
DEG = math.degrees(1.0)
Q15 = 1.0 / 32767.0

# (entity path, arrays column, scale, legend) grouped by panel (the first path segment).
SERIES: list[tuple[str, str, float, str]] = [
    ("pitch/plant", "pitch", DEG, "pitch, plant [deg]"),
    ("pitch/firmware", "est_pitch", DEG, "pitch, firmware estimate [deg]"),
    ("pitch_rate/plant", "pitch_rate", DEG, "pitch rate, plant [deg/s]"),
    ("pitch_rate/firmware", "est_rate", DEG, "pitch rate, gyro [deg/s]"),
    ("torque/demand", "tau_cmd", 1.0, "torque demand [N m]"),
    ("torque/motors", "motor_torque", 1.0, "motor torque, plant [N m]"),
    ("tdc/h_hat", "h_hat", 1.0, "TDC estimate h_hat [rad/s^2]"),
    ("duty/left", "duty_act_l", Q15, "duty left"),
    ("duty/right", "duty_act_r", Q15, "duty right"),
    ("current/left", "i_l", 1.0, "motor current left [A]"),
    ("current/right", "i_r", 1.0, "motor current right [A]"),
    ("wheel_speed/plant", "speed", 1.0, "axle speed, plant [m/s]"),
    ("wheel_speed/firmware", "est_speed", 1.0, "axle speed, firmware [m/s]"),
    ("timing/rtt_ms", "rtt_ms", 1.0, "SENSOR -> ACTUATE round trip [ms]"),
    ("timing/lateness_ms", "lateness_us", 1e-3, "step start lateness [ms]"),
    ("cycles/control_step", "fw_cycles", 1.0, "control step [cycles]"),
    ("disturbance/lean_torque", "lean_torque", 1.0, "rider lean torque [N m]"),
    ("disturbance/push_force", "push_force", 1.0, "push [N]"),
    ("disturbance/active_faults", "active_faults", 1.0, "active fault bits (docs/faults.md)"),
]
PANELS = list(dict.fromkeys(path.split("/")[0] for path, *_ in SERIES))
TIMELINE = "plant_time"


def blueprint():  # type: ignore[no-untyped-def]
    import rerun.blueprint as rrb

    views = [rrb.TimeSeriesView(origin=f"/{p}", name=p.replace("_", " ")) for p in PANELS]
    return rrb.Blueprint(rrb.Grid(*views), collapse_panels=True)


class RerunRecorder:
    """Writes ``path`` (.rrd) as the run goes; ``close`` flushes it (no footer). With ``live_url``
    (a gRPC URL of a viewer, see LiveViewer) the same data also streams there."""

    def __init__(self, path: Path, name: str, live_url: str | None = None) -> None:
        import rerun as rr

        self._rr = rr
        self.path = path
        self.part = path.with_name(path.name + ".part")  # renamed to ``path`` when complete
        # Rows per batch: 4 a second while a viewer watches, else one a second (every batch
        # is one chunk per series, ~1.5 kB of overhead each in the file).
        self.batch_rows = 25 if live_url else 100
        self.live_url = live_url
        self._stuck = False  # the SDK's writer stopped answering (see _flush)
        self.rec = rr.RecordingStream("hil-bench", recording_id=name)
        if live_url is None:
            self.rec.save(str(self.part), default_blueprint=blueprint(), write_footer=False)
        else:
            try:
                grpc = rr.GrpcSink(live_url)
            except RuntimeError as e:  # not a URL rerun streams to
                from hil_bench.errors import UserError

                raise UserError(f"viewer URL {live_url} (--connect): {e}") from None
            self.rec.set_sinks(rr.FileSink(str(self.part), write_footer=False), grpc,
                               default_blueprint=blueprint())
        for entity, _, _, label in SERIES:
            self.rec.log(entity, rr.SeriesLines(names=label), static=True)
        self.sent = 0

    def flush(self, arr: np.ndarray, rows: int, final: bool = False) -> None:
        """Send rows [sent, rows) of the run's arrays once a batch is full (or ``final``)."""
        if rows - self.sent < (1 if final else self.batch_rows):
            return
        with self._storage():
            self._send(arr, rows)

    def _send(self, arr: np.ndarray, rows: int) -> None:
        rr = self._rr
        part = arr[self.sent : rows]
        times = rr.TimeColumn(TIMELINE, duration=np.asarray(part["t"], dtype=np.float64))
        for entity, col, scale, _ in SERIES:
            values = np.asarray(part[col], dtype=np.float64) * scale
            self.rec.send_columns(entity, indexes=[times], columns=rr.Scalars.columns(
                scalars=values))
        self.sent = rows

    def close(self) -> None:
        """Finish the file and give it its name. One the SDK could not finish (a full disk)
        gets its name too: it holds every batch written before the fault, and rerun reads
        it as it reads a file a crash cut short, as the arrays hold their rows to there."""
        error: StorageError | None = None
        for step in (self._flush, self._disconnect):
            try:
                with self._storage():
                    step()
            except StorageError as e:
                if self.live_url is not None and "gRPC" in str(e):
                    # The viewer's sink failed, not the file's (rerun names it so): the
                    # viewer was closed or never came; the file has every row.
                    log.warning(f"hil-bench: warning: the rerun viewer at {self.live_url} "
                                "went away during the run; the recording file is complete")
                else:
                    error = error or e
        with self._storage():
            cut_to_whole_messages(self.part)  # a full disk may have cut the last one
            os.replace(self.part, self.path)
        if error is not None:
            raise error

    def _flush(self) -> None:
        """Everything sent reaches the sinks, for at most FLUSH_S. The SDK's file writer
        stops answering once a write failed (a disk another process filled): a flush with
        no bound waited for ever, and so would disconnect() and rerun's own flush at exit.
        A timeout (its RuntimeError, a StorageError here) abandons the stream instead."""
        try:
            self.rec.flush(timeout_sec=FLUSH_S)
        except RuntimeError:
            self._stuck = True
            _abandon(self.rec)
            raise

    def _disconnect(self) -> None:
        if not self._stuck:
            self.rec.disconnect()

    @contextlib.contextmanager
    def _storage(self) -> Iterator[None]:
        """The SDK's file writer fails with a RuntimeError (a full disk, say): a StorageError
        naming the file."""
        try:
            yield
        except (RuntimeError, OSError) as e:
            raise StorageError(f"{self.path}: the rerun recording could not be written ({e});"
                               " it holds what was written before, the arrays are complete"
                               ) from None


def _abandon(rec: Any) -> None:
    """Keep a stream whose writer stopped answering from ever being flushed again: rerun's
    exit handler, its ``__del__`` (at the interpreter's exit) and a drop all wait for the
    writer. It is kept referenced, its class made one without ``__del__``."""
    import rerun as rr

    class Abandoned(type(rec)):  # type: ignore[misc]
        def __del__(self) -> None:
            pass

    rec.__class__ = Abandoned
    _ABANDONED.append(rec)
    rr.unregister_shutdown()


# rerun's file framing: a stream header ("RRF2", version, options), then messages, each a
# header (kind, payload length: u64 little-endian) and its payload.
RRD_MAGIC, RRD_STREAM_HEADER = b"RRF2", 12
RRD_MESSAGE_HEADER = struct.Struct("<QQ")


def cut_to_whole_messages(path: Path) -> int:
    """Cut an .rrd back to its last whole message; returns the bytes cut. rerun refuses a
    whole file whose last message is cut short ("exceeds file size"), which is what a disk
    that filled under the SDK's writer thread leaves; the messages before it are intact."""
    size = path.stat().st_size
    with path.open("r+b") as fh:
        if fh.read(len(RRD_MAGIC)) != RRD_MAGIC:
            return 0  # not a framing this knows: leave it as rerun wrote it
        end = RRD_STREAM_HEADER
        while end < size:
            fh.seek(end)
            head = fh.read(RRD_MESSAGE_HEADER.size)
            if len(head) < RRD_MESSAGE_HEADER.size:
                break
            _, length = RRD_MESSAGE_HEADER.unpack(head)
            if end + RRD_MESSAGE_HEADER.size + length > size:
                break
            end += RRD_MESSAGE_HEADER.size + length
        if end < size:
            fh.truncate(end)
    return size - min(end, size)


def count_rows(path: Path) -> dict[str, int]:
    """Rows per entity in an .rrd, read back with rerun's own reader."""
    from rerun.chunk import RrdReader

    counts: dict[str, int] = {}
    with warnings.catch_warnings():  # "no footer": written so on purpose, see above
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = RrdReader(str(path))
    for chunk in reader.stream():
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


class LiveViewer:
    """A rerun viewer the run streams to: the native one (``spawn``) or the web viewer
    served on 127.0.0.1 only (``serve``). Started with an argument list, never a shell.

    A run streams only into a viewer it started: ports already taken (a viewer left open,
    another run's) are refused with one line before any work (``--connect`` streams into
    such a viewer on purpose). The web server dies with the bench, even a SIGKILLed one:
    the kernel sends it SIGTERM when its parent dies (PR_SET_PDEATHSIG); a process group
    alone would outlive a parent that could not clean up. The native viewer is the user's
    window and stays open after the run."""

    GRPC_PORT = 9876
    WEB_PORT = 9090
    URL = f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"  # what --connect streams to by default
    START_S = 20.0  # for the viewer to listen, on a loaded machine

    @staticmethod
    def executable() -> str:
        """The rerun viewer binary that rerun-sdk installs (not its Python wrapper, which
        starts the binary as a child of its own: a signal to the wrapper would orphan it)."""
        import importlib.util
        import shutil

        spec = importlib.util.find_spec("rerun_cli")
        if spec is not None and spec.origin is not None:
            exe = Path(spec.origin).parent / "rerun"
            if exe.exists():
                return str(exe)
        found = shutil.which("rerun")
        if found is None:
            from hil_bench.errors import UserError

            raise UserError("the rerun viewer is not installed (pip install rerun-sdk)")
        return found

    def __init__(self, kind: str) -> None:
        import subprocess

        serve = kind == "serve"
        ports = (self.GRPC_PORT, self.WEB_PORT) if serve else (self.GRPC_PORT,)
        for port in ports:
            check_port_free(port)
        args = [self.executable(), "--port", str(self.GRPC_PORT), "--bind", "127.0.0.1",
                "--expect-data-soon"]
        if serve:
            args += ["--serve-web", "--web-viewer-port", str(self.WEB_PORT)]
        # A session of its own: Ctrl-C in the terminal is the bench's to handle, and close()
        # ends the server's whole group.
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     start_new_session=True,
                                     preexec_fn=die_with_parent(os.getpid()) if serve else None)
        self.url = self.URL
        self.web_url = f"http://127.0.0.1:{self.WEB_PORT}/?url={self.url}" if serve else None
        try:
            self._wait_listening(ports)
        except BaseException:
            self.stop()
            raise

    def _wait_listening(self, ports: tuple[int, ...]) -> None:
        """Until the viewer this started listens on ``ports`` (it exits when it cannot bind
        them: a port taken since the check is the same one line)."""
        import time

        from hil_bench.errors import RunError

        deadline = time.monotonic() + self.START_S
        waiting = list(ports)
        while waiting:
            code = self.proc.poll()
            if code is not None:
                for port in ports:
                    check_port_free(port)
                headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
                hint = "; with no display, --serve" if headless and self.web_url is None else ""
                raise RunError(f"the rerun viewer exited at start (status {code}{hint})")
            if time.monotonic() > deadline:
                raise RunError(f"the rerun viewer did not listen on 127.0.0.1:{waiting[0]} "
                               f"within {self.START_S:g} s")
            if _accepts(waiting[0]):
                waiting.pop(0)
            else:
                time.sleep(0.05)

    def close(self) -> None:
        """The viewer stays open for the user (native); the web server stops with the run."""
        if self.web_url is not None:
            self.stop()

    def stop(self) -> None:
        """End the viewer, whichever kind (a run that never started has nothing to show)."""
        import signal
        import subprocess

        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent: int):  # type: ignore[no-untyped-def]  # a preexec_fn
    """For a child: SIGTERM when the process ``parent`` dies, however it dies (the kernel
    sends it when the thread that forked the child exits: the bench's main thread); and
    an exit now if it died before the call."""
    import ctypes
    import signal

    libc = ctypes.CDLL(None, use_errno=True)

    def apply() -> None:
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent:
            os._exit(1)
    return apply


def check_viewer(url: str) -> None:
    """``url`` (--connect) names a rerun viewer that listens now: one line, exit 2, else."""
    from urllib.parse import urlsplit

    from hil_bench.errors import UserError

    parts = urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise UserError(f"--connect {url}: not a rerun viewer URL (rerun+http://HOST:PORT/proxy)")
    port = parts.port or LiveViewer.GRPC_PORT
    try:
        with socket.create_connection((parts.hostname, port), 2.0):
            pass
    except OSError as e:
        raise UserError(f"--connect {url}: no viewer listens at {parts.hostname}:{port} "
                        f"({e.strerror or e}); start one, or use --viewer or --serve") from None


def check_port_free(port: int) -> None:
    """A one-line UserError when something listens on 127.0.0.1:``port`` (a rerun viewer
    that was left open, another run's): a run streams only into a viewer it started."""
    from hil_bench.errors import UserError

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is free
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            raise UserError(f"port {port} (127.0.0.1) is in use by another process: a rerun "
                            "viewer left running? --connect streams into it") from None


def _accepts(port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.5):
        return True
    return False
