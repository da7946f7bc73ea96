"""Byte transports: anything pyserial opens, and a virtual serial pair for tests.

A transport is any object with pyserial's ``write``, ``read``, ``in_waiting``, ``timeout``
and ``close``. The link only needs "wait at most t for bytes, return what came"
(read_available), which is done with select where the transport has a file descriptor
(device, pty, socket://) and with the transport's own timeout otherwise (loop://).
Frames are found by their 0x00 delimiters, never by timing (pyserial ignores
inter_byte_timeout on POSIX).
"""

from __future__ import annotations

import array
import fcntl
import logging
import os
import select
import termios
import time
import tty
from pathlib import Path
from typing import Protocol, runtime_checkable

import serial
from serial import serialposix

from hil_bench.errors import UserError
from hil_bench.link.protocol import DEFAULT_BAUD

log = logging.getLogger(__name__)


@runtime_checkable
class Transport(Protocol):
    """The part of pyserial's interface the link uses."""

    timeout: float | None

    def write(self, data: bytes, /) -> int | None: ...

    def read(self, size: int = 1, /) -> bytes: ...

    @property
    def in_waiting(self) -> int: ...

    def close(self) -> None: ...


def open_transport(
    url: str, baudrate: int = DEFAULT_BAUD, timeout: float = 0.01, low_latency: bool = True
) -> serial.SerialBase:
    """Open a device path, pty, ``socket://host:port``, ``loop://`` or any pyserial URL.

    ``timeout`` is only the polling step for transports without a file descriptor.
    ``low_latency`` asks USB serial adapters (FTDI: 16 ms latency timer by default) for
    low-latency mode; ptys and others refuse, which is fine. A port that cannot be opened
    is a UserError naming it.
    """
    # A device is opened exclusively (an flock): a second bench on the same port would steal
    # frames from the first. URL transports (socket://, loop://) have nothing to lock.
    kw = {} if "://" in url else {"exclusive": True}
    try:
        port = serial.serial_for_url(url, baudrate=baudrate, timeout=timeout, **kw)
    except (serial.SerialException, ValueError, OSError) as e:
        if "exclusively lock" in str(e):
            raise UserError(f"{url} is in use by another process") from None
        raise UserError(f"cannot open serial port {url}: {e}") from None
    if low_latency and hasattr(port, "set_low_latency_mode"):
        try:
            port.set_low_latency_mode(True)
        except (OSError, ValueError, NotImplementedError) as e:
            is_pty = os.path.realpath(url).startswith("/dev/pts/")
            (log.debug if is_pty else log.warning)("%s: no low-latency mode (%s)", url, e)
        _warn_latency_timer(url)
    return port


SYSFS_TTY = Path("/sys/class/tty")


def _warn_latency_timer(url: str) -> None:
    """FTDI-style adapters hold received bytes up to their latency timer (16 ms by default)
    before passing them on: more than a whole 10 ms period. Warn when it is still above 1."""
    path = SYSFS_TTY / Path(os.path.realpath(url)).name / "device/latency_timer"
    try:
        ms = int(path.read_text().strip())
    except (OSError, ValueError):
        return  # not a USB serial adapter with a latency timer (or not Linux)
    if ms > 1:
        log.warning("%s: the adapter's latency timer is %d ms, which delays every reply by up "
                    "to that; set it to 1: echo 1 > %s", url, ms, path)


def _fileno(t: object) -> int | None:
    try:
        fd = t.fileno()  # type: ignore[attr-defined]
    except (AttributeError, NotImplementedError, OSError, ValueError, serial.SerialException):
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def raw_fd(t: object) -> int | None:
    """The descriptor of a plain POSIX pyserial port (a device or a pty), or None.

    The link reads and writes it directly: pyserial's write adds a select() and a Timeout
    object to every call, its read a loop of them, which costs a few microseconds each on
    the 1 kHz path (docs/bench.md). The port stays open through pyserial (its settings, its
    lock, its close)."""
    if not isinstance(t, serialposix.Serial):
        return None
    return _fileno(t)


def write_fd(fd: int, data: bytes | bytearray | memoryview) -> None:
    """All of data to a non-blocking descriptor, waiting for room if the driver is full."""
    view = memoryview(data)
    while view:
        try:
            n = os.write(fd, view)
        except BlockingIOError:
            select.select([], [fd], [])
            continue
        view = view[n:]


def read_fd(fd: int, timeout: float, spin_s: float = 0.0) -> bytes:
    """Wait at most timeout [s] for bytes on fd; all there are, or b"" if none came.
    A descriptor that is readable but gives nothing is a port gone (pyserial's check).

    ``spin_s``: first poll without sleeping for up to that long. A process blocked in
    select() takes tens of microseconds to wake on a VM, and its next steps then run up to
    twice slower from cold caches (docs/bench.md, "Where the microseconds go")."""
    if spin_s > 0.0:
        start = time.perf_counter()
        end = start + min(spin_s, timeout)
        while True:
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                data = b""
            if data:
                return data  # (an empty read is no data yet: the port's VMIN is 0)
            now = time.perf_counter()
            if now >= end:
                break
        timeout -= now - start
    if not select.select([fd], [], [], max(0.0, timeout))[0]:
        return b""
    try:
        data = os.read(fd, 4096)
    except BlockingIOError:
        return b""
    if not data:
        raise serial.SerialException("device reports readiness to read but returned no data "
                                     "(device disconnected or multiple access on port?)")
    return data


def read_available(t: Transport, timeout: float) -> bytes:
    """Wait at most timeout [s] for the first byte; return all bytes there are (or b"")."""
    own = getattr(t, "read_available", None)
    if own is not None:
        return own(timeout)
    fd = raw_fd(t)
    if fd is not None:
        return read_fd(fd, timeout)
    n = t.in_waiting
    if n:
        return t.read(n)
    fd = _fileno(t)
    if fd is not None:
        if not select.select([fd], [], [], max(0.0, timeout))[0]:
            return b""
        return t.read(max(1, t.in_waiting))
    data = t.read(1)  # no descriptor (loop://): waits up to t.timeout
    return data + t.read(t.in_waiting) if data else data


class FdTransport:
    """A raw file descriptor (a pty master) with the pyserial calls the link uses."""

    def __init__(self, fd: int, timeout: float | None = 0.1, name: str = "fd") -> None:
        self.fd = fd
        self.timeout = timeout
        self.name = name

    def fileno(self) -> int:
        return self.fd

    def write(self, data: bytes, /) -> int:
        write_fd(self.fd, data)
        return len(data)

    def read_available(self, timeout: float) -> bytes:
        if not select.select([self.fd], [], [], max(0.0, timeout))[0]:
            return b""
        try:
            return os.read(self.fd, 4096)
        except OSError:  # EIO: the other end is closed
            return b""

    def read(self, size: int = 1, /) -> bytes:
        """Up to size bytes, waiting at most ``timeout`` in total (pyserial semantics)."""
        out = bytearray()
        budget = self.timeout
        while len(out) < size:
            ready = select.select([self.fd], [], [], budget)[0]
            if not ready:
                break
            try:
                chunk = os.read(self.fd, size - len(out))
            except OSError:
                break
            if not chunk:
                break
            out += chunk
            budget = 0.0 if self.timeout is not None else None  # then take what is there
        return bytes(out)

    @property
    def in_waiting(self) -> int:
        buf = array.array("i", [0])
        fcntl.ioctl(self.fd, termios.FIONREAD, buf)
        return buf[0]

    def reset_input_buffer(self) -> None:
        termios.tcflush(self.fd, termios.TCIFLUSH)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class PtyPair:
    """A virtual serial pair on one pseudo-terminal.

    ``device`` is the slave's path: open it with open_transport() like a real port (the
    bench's end, as with simavr's uart_pty). ``peer`` is the master end as an FdTransport
    (the MCU's end). The pty is put in raw mode before any traffic, or the line discipline
    would echo and translate bytes. The pair keeps a slave descriptor open so that the
    master does not see EIO while the bench end reopens.
    """

    def __init__(self, timeout: float | None = 0.1) -> None:
        master, slave = os.openpty()
        tty.setraw(slave, termios.TCSANOW)
        self._slave = slave
        self.device = os.ttyname(slave)
        self.peer = FdTransport(master, timeout=timeout, name=f"pty master of {self.device}")

    def close(self) -> None:
        self.peer.close()
        if self._slave >= 0:
            os.close(self._slave)
            self._slave = -1

    def __enter__(self) -> PtyPair:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
