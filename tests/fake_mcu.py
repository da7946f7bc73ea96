"""A stand-in MCU on a pty pair, in a thread of the test: it speaks the wire protocol with
whatever HELLO, ACTUATE and STOP behaviour a test needs (firmware that misbehaves)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from hil_bench.config import load_run
from hil_bench.link import PtyPair
from hil_bench.link.protocol import (
    PROTOCOL_VERSION,
    Actuate,
    Hello,
    HelloRequest,
    Sensor,
    Status,
    StatusRequest,
    Stop,
    StreamDecoder,
    encode_frame,
)
from hil_bench.params import params_for_run, params_hash


def hello_for(scenario: str = "paper-delay2", **changes: int) -> Hello:
    """The HELLO the firmware built for ``scenario`` would send, with ``changes``."""
    params = params_for_run(load_run(scenario))
    fields = {"version": PROTOCOL_VERSION, "build_id": 1, "param_hash": params_hash(params),
              "f_cpu": 16_000_000, "mode": params.mode, **changes}
    return Hello(**fields)


@dataclass
class FakeMcu:
    """Answers HELLO_REQ with ``hello``, SENSOR with ACTUATE(``duty``), STATUS_REQ with a
    STATUS; STOP too unless ``ignore_stop``. ``stops`` counts the STOPs received."""

    hello: Hello = field(default_factory=hello_for)
    duty: int = 0
    ignore_stop: bool = False

    def __enter__(self) -> FakeMcu:
        self.pair = PtyPair()
        self.device = self.pair.device
        self._stop = threading.Event()
        self._seq = 0
        self.stops = 0
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.pair.close()

    def _send(self, msg: object) -> None:
        self.pair.peer.write(encode_frame(msg, self._seq))  # type: ignore[arg-type]
        self._seq = (self._seq + 1) & 0xFFFF

    def _serve(self) -> None:
        dec = StreamDecoder()
        while not self._stop.is_set():
            try:
                data = self.pair.peer.read_available(0.02)
            except OSError:
                return
            for ev in dec.feed(data):
                self._answer(getattr(ev, "msg", None), getattr(ev, "seq", 0))

    def _answer(self, m: object, seq: int) -> None:
        self.stops += isinstance(m, Stop)
        if isinstance(m, HelloRequest):
            self._send(self.hello)
        elif isinstance(m, Sensor):
            self._send(Actuate(seq, self.duty, self.duty, 1, 50_000, 0.0, 0.0, 0.0))
        elif isinstance(m, StatusRequest) or (isinstance(m, Stop) and not self.ignore_stop):
            self._send(Status(9, 1000, 10, 0, 0, 0, 0, 512))
