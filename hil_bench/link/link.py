"""One end of the link: sends messages with sequence numbers, receives frames, keeps stats."""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable

from hil_bench.errors import RunError
from hil_bench.link.protocol import (
    Actuate,
    ErrorEvent,
    Frame,
    Hello,
    HelloRequest,
    Message,
    Sensor,
    Status,
    StatusRequest,
    StreamDecoder,
    encode_frame,
)
from hil_bench.link.stats import LinkStats, RttTracker, SeqTracker
from hil_bench.link.transport import Transport, raw_fd, read_available, read_fd, write_fd


class Link:
    """Frames over a transport (pyserial port, FdTransport, FaultyTransport...).

    send() numbers frames with this end's counter (+1 per frame, wraps); resend() sends the
    last frame again with the same seq. recv() returns frames in arrival order; duplicates
    (same seq again) are counted and not returned, late (reordered) frames are returned and
    counted. Round-trip times are measured from send(Sensor) to the arrival of the Actuate
    that echoes its seq (the one measurement: await_actuate returns it too).
    """

    def __init__(
        self, transport: Transport, *, clock: Callable[[], float] = time.perf_counter
    ) -> None:
        self.transport = transport
        self.clock = clock
        self.decoder = StreamDecoder()
        self.rx_seq = SeqTracker()
        self.rtt = RttTracker()
        self.recent_errors: deque[ErrorEvent] = deque(maxlen=32)  # for diagnostics
        self._pending: deque[Frame] = deque()
        self._rtt_of: dict[int, float] = {}  # echo seq -> RTT [s] of Actuates not yet taken
        self.last_answer: tuple[float, float] | None = None  # (arrival, RTT) of the newest
        self._last_wire = b""
        self.sent_at = 0.0  # when the last send() began (this link's clock)
        self.write_s = 0.0  # how long the last send()'s write took [s]
        self.decode_s = 0.0  # time spent decoding received bytes, all told [s]
        self._tx_seq = 0
        self._frames_sent = 0
        self._frames_resent = 0
        self._bytes_sent = 0
        self._bytes_received = 0

    # -- sending --

    def send(self, msg: Message) -> int:
        """Send msg; return the seq it was sent with."""
        seq = self._tx_seq
        self._tx_seq = (seq + 1) & 0xFFFF
        data = encode_frame(msg, seq)
        self.sent_at = self.clock()  # the round trip's start (before a write that may stall)
        if isinstance(msg, Sensor):
            self.rtt.sent(seq, self.sent_at)
        self._write(data)
        self.write_s = self.clock() - self.sent_at
        self._last_wire = data
        return seq

    def resend(self) -> None:
        """The last frame again, same seq (its RTT still counts from the first send)."""
        self._write(self._last_wire)
        self._frames_resent += 1

    def _write(self, data: bytes) -> None:
        fd = raw_fd(self.transport)
        if fd is not None:
            write_fd(fd, data)
        else:
            self.transport.write(data)
        self._frames_sent += 1
        self._bytes_sent += len(data)

    # -- receiving --

    def recv(self, timeout: float, spin_until: float = 0.0) -> Frame | None:
        """The next frame, waiting at most timeout [s]; None if none came. Until
        ``spin_until`` (this link's clock) a port's descriptor is polled without sleeping."""
        if self._pending:
            return self._pending.popleft()
        deadline = self.clock() + timeout
        while True:
            data = self._read(max(0.0, deadline - self.clock()), spin_until)
            if data:
                self._ingest(data)
                if self._pending:
                    return self._pending.popleft()
            elif self.clock() >= deadline:
                return None  # past the deadline, bytes already there are still read

    def _read(self, timeout: float, spin_until: float) -> bytes:
        fd = raw_fd(self.transport)
        spin = spin_until - self.clock()
        if fd is not None and spin > 0.0:
            return read_fd(fd, timeout, spin)
        return read_available(self.transport, timeout)

    def recv_type(self, cls: type, timeout: float) -> Frame | None:
        """Wait for a frame carrying a cls message; frames of other types are discarded."""
        deadline = self.clock() + timeout
        while True:
            frame = self.recv(max(0.0, deadline - self.clock()))
            if frame is None:
                return None
            if isinstance(frame.msg, cls):
                return frame

    def _ingest(self, data: bytes) -> None:
        now = self.clock()
        self._bytes_received += len(data)
        for ev in self.decoder.feed(data):
            if isinstance(ev, ErrorEvent):
                self.recent_errors.append(ev)
                continue
            if isinstance(ev.msg, Hello) and ev.seq == 0 and self.rx_seq.newest:
                self.rx_seq.restart(0)  # the MCU's first frame after a reset
            elif self.rx_seq.update(ev.seq) == "duplicate":
                continue
            if isinstance(ev.msg, Actuate):
                rtt = self.rtt.answered(ev.msg.echo_seq, now)
                if rtt is not None:
                    self.last_answer = (now, rtt)
                    if len(self._rtt_of) >= 1024:  # answers nobody waited for: forget them
                        self._rtt_of.clear()
                    self._rtt_of[ev.msg.echo_seq] = rtt
            self._pending.append(ev)
        self.decode_s += self.clock() - now

    # -- the answer to a SENSOR --

    def await_actuate(
        self,
        seq: int,
        reply_by: float,
        on_status: Callable[[Status], None],
        resend_every: float | None = None,
        on_late: Callable[[Actuate, float], None] | None = None,
        spin_until: float = 0.0,
    ) -> tuple[Actuate, float] | None:
        """The ACTUATE answering SENSOR ``seq`` and its round trip [s], or None after
        ``reply_by`` (on this link's clock). Answers that come too late (to earlier
        samples, or to this one once ``reply_by`` has passed: what has arrived by then is
        read first) go to ``on_late`` with their round trip; STATUS frames the MCU sends on
        its own (failsafe) go to ``on_status``. With ``resend_every``, the SENSOR is sent
        again (same seq) after each such wait. Until ``spin_until`` the port is polled
        without sleeping (``recv``)."""
        next_resend = math.inf if resend_every is None else self.clock() + resend_every
        while True:
            now = self.clock()
            if now >= reply_by:
                self._take_late(on_status, on_late)
                return None
            if now >= next_resend:
                self.resend()
                next_resend = now + (resend_every or 0.0)
            frame = self.recv(min(reply_by, next_resend) - now, spin_until)
            if frame is None:
                continue
            got = self._answer(frame, seq, on_status, on_late)
            if got is not None:
                return got

    def _answer(self, frame: Frame, seq: int, on_status: Callable[[Status], None],
                on_late: Callable[[Actuate, float], None] | None) -> tuple[Actuate, float] | None:
        """A frame met while waiting for the answer to ``seq``: that answer, or None."""
        m = frame.msg
        if isinstance(m, Status):
            on_status(m)
        elif isinstance(m, Actuate):
            rtt = self._rtt_of.pop(m.echo_seq, math.nan)
            if m.echo_seq == seq:
                return m, rtt
            if on_late is not None:
                on_late(m, rtt)
        return None

    def _take_late(self, on_status: Callable[[Status], None],
                   on_late: Callable[[Actuate, float], None] | None) -> None:
        """At a deadline: the frames already received (or readable without waiting) are
        late answers; whether the awaited one is among them tells a bench that looked too
        late from an answer that came too late."""
        while (frame := self.recv(0.0)) is not None:
            self._answer(frame, -1, on_status, on_late)

    # -- requests --

    def hello(self, timeout: float = 0.5, tries: int = 4,
              alive: Callable[[], None] | None = None) -> Hello:
        """Ask for HELLO (again after each timeout); RunError if the MCU never answers.
        ``alive`` is called before each try: it raises when the MCU is known to be gone."""
        for _ in range(tries):
            if alive is not None:
                alive()
            self.send(HelloRequest())
            frame = self.recv_type(Hello, timeout)
            if frame is not None:
                assert isinstance(frame.msg, Hello)
                return frame.msg
        raise RunError(f"no HELLO from the MCU after {tries} tries of {timeout:g} s")

    def status(self, timeout: float = 0.5) -> Status | None:
        self.send(StatusRequest())
        frame = self.recv_type(Status, timeout)
        return None if frame is None else frame.msg  # type: ignore[return-value]

    # -- statistics --

    def stats(self) -> LinkStats:
        return LinkStats.collect(
            self.decoder.counts,
            self.rx_seq,
            self._frames_sent,
            self._frames_resent,
            self._bytes_sent,
            self._bytes_received,
        )

    def report(self) -> dict[str, dict[str, float | int]]:
        """Link statistics, RTT summary and, if the transport injects faults, its counts."""
        out: dict[str, dict[str, float | int]] = {
            "link": {**self.stats().as_dict(), **self.rtt.summary_ms()}
        }
        fault_report = getattr(self.transport, "fault_report", None)
        if fault_report is not None:
            out.update(fault_report())
        return out

    def close(self) -> None:
        self.transport.close()
