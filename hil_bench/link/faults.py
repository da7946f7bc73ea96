"""Seeded fault injection around any transport: drop, corrupt, duplicate, delay, garbage.

The wrapper works on whole frames (split at 0x00), on the frames its end writes ("tx"),
reads ("rx"), or both: the bench cannot make real firmware drop a frame, so faults on the
MCU -> bench direction are injected on the bench's receive path. Per frame, in order:

- garbage=P[:N]  before the frame, a burst of 1..N random non-zero bytes and a 0x00
                 (N default 16): the receiver must count one bad frame and keep the next
- drop=P         the frame is not delivered
- corrupt=P      each byte of the frame (delimiter included) has one random bit flipped
                 with probability P
- delay=P[:MS]   the frame is held MS milliseconds (default 10, one sample period) while
                 later frames pass it: it arrives late and out of order
- dup=P          the frame is delivered twice
- seed=S         random seed (integer, default 0); the same seed gives the same faults
- dir=D          tx, rx or both (default both)

As a string: comma-separated key=value, e.g.
``drop=0.01,corrupt=0.001,dup=0.01,delay=0.02:3,garbage=0.01:16,seed=1``; from a scenario's
``[faults]`` table the same keys (``delay = "0.02:3"`` or ``delay = 0.02, delay_ms = 3``;
``garbage_max`` likewise). Bad input raises ValueError naming the key and value.
"""

from __future__ import annotations

import dataclasses
import heapq
import random
import time
import typing
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from hil_bench.link.protocol import MAX_WIRE
from hil_bench.link.transport import Transport, read_available
from hil_bench.schema import ConfigError, check_value, p

DIRECTIONS = ("tx", "rx", "both")
_MAX_GARBAGE = 1024


def _probability() -> Any:
    return p(0.0, lo=0.0, hi=1.0, means="a probability")


@dataclass(frozen=True, slots=True)
class FaultConfig:
    """The faults to inject; each field's type and range checked by hil_bench.schema."""

    drop: float = _probability()
    corrupt: float = _probability()  # per byte
    dup: float = _probability()
    delay: float = _probability()
    delay_ms: float = p(10.0, lo=0.0, hi=60_000.0)
    garbage: float = _probability()
    garbage_max: int = p(16, lo=1, hi=_MAX_GARBAGE)
    seed: int = p(0)
    direction: str = p("both", choices=DIRECTIONS)  # the key "dir"

    @property
    def active(self) -> bool:
        return any((self.drop, self.corrupt, self.dup, self.delay, self.garbage))

    @classmethod
    def parse(cls, spec: str) -> FaultConfig:
        """From the CLI form "drop=0.01,delay=0.02:3,seed=1" ("" or "none": no faults)."""
        spec = spec.strip()
        if spec in ("", "none"):
            return cls()
        items: dict[str, str] = {}
        for part in spec.split(","):
            key, eq, value = part.partition("=")
            key = key.strip()
            if not eq or not key:
                raise ValueError(f"faults: {part.strip()!r} is not key=value")
            if key in items:
                raise ValueError(f"faults: {key} given twice")
            items[key.strip()] = value.strip()
        return cls.from_dict(items)

    @classmethod
    def from_dict(cls, table: Mapping[str, object]) -> FaultConfig:
        """From a scenario's [faults] table; values may be numbers or the CLI strings."""
        unknown = [k for k in table if k not in _KEYS]
        if unknown:
            raise ValueError(f"faults: unknown key {unknown[0]!r} (known: {', '.join(_KEYS)})")
        kw = {_FIELD_OF.get(key, key): _checked(key, value, written)
              for key, value, written in _split_pairs(table)}
        return cls(**kw)  # type: ignore[arg-type]

    def as_table(self) -> dict[str, object]:
        """The scenario [faults] table form; FaultConfig.from_dict(c.as_table()) == c."""
        return {"drop": self.drop, "corrupt": self.corrupt, "dup": self.dup,
                "delay": self.delay, "delay_ms": self.delay_ms, "garbage": self.garbage,
                "garbage_max": self.garbage_max, "seed": self.seed, "dir": self.direction}

    def __str__(self) -> str:
        """The CLI form; FaultConfig.parse(str(c)) == c."""
        return (
            f"drop={self.drop:g},corrupt={self.corrupt:g},dup={self.dup:g},"
            f"delay={self.delay:g}:{self.delay_ms:g},garbage={self.garbage:g}:{self.garbage_max},"
            f"seed={self.seed},dir={self.direction}"
        )


_FIELD_OF = {"dir": "direction"}  # a table key whose field has another name
_FIELDS = {f.name: f for f in dataclasses.fields(FaultConfig)}
_TYPES = typing.get_type_hints(FaultConfig)
_KEYS = tuple({v: k for k, v in _FIELD_OF.items()}.get(n, n) for n in _FIELDS)
_PAIRS = {"delay": "delay_ms", "garbage": "garbage_max"}  # "P:N" sets both


def _split_pairs(table: Mapping[str, object]) -> list[tuple[str, object, str]]:
    """(key, value, what the user wrote: "delay='0.1:3'") for every key, a "P:N" value of
    delay or garbage split into its two keys."""
    out: list[tuple[str, object, str]] = []
    for key, value in table.items():
        extra = _PAIRS.get(key)
        if extra is not None and isinstance(value, str) and ":" in value:
            if extra in table:
                raise ValueError(f"faults: {extra} given twice ({key}={value!r})")
            prob, _, n = value.partition(":")
            out += [(key, prob, f"{key}={value!r}"), (extra, n, f"{key}={value!r}")]
        else:
            out.append((key, value, f"{key}={value!r}"))
    return out


def _checked(key: str, value: object, written: str) -> object:
    """``value`` of table key ``key`` checked against its field (hil_bench.schema); the
    error starts with what the user wrote: "faults: drop='2': drop = 2.0 is out of ..."."""
    name = _FIELD_OF.get(key, key)
    typ = _TYPES[name]
    if isinstance(value, str) and typ is not str:
        value = _from_text(value, typ)
    try:
        return check_value(value, typ, dict(_FIELDS[name].metadata), key)
    except ConfigError as e:
        raise ValueError(f"faults: {written}: {e}") from None


def _from_text(text: str, typ: type) -> object:
    """The CLI's text as a number of ``typ``; unchanged if it is none (the check says so)."""
    try:
        return typ(text)
    except ValueError:
        return text


@dataclass(slots=True)
class FaultCounts:
    """What was injected on one direction."""

    frames: int = 0  # frames that passed the injector
    dropped: int = 0
    corrupted: int = 0  # frames with at least one flipped bit
    corrupted_bytes: int = 0
    duplicated: int = 0
    delayed: int = 0
    garbage_bursts: int = 0
    garbage_bytes: int = 0


@dataclass(slots=True)
class _Injector:
    """Faults for one direction: frame in, bytes to deliver now (or later) out."""

    cfg: FaultConfig
    rng: random.Random
    name: str  # "tx" or "rx"
    counts: FaultCounts = field(default_factory=FaultCounts)
    held: list[tuple[float, int, bytes]] = field(default_factory=list)  # heap: release time
    _order: int = 0
    used: bool = False  # enabled at some time: its counts are reported

    @property
    def enabled(self) -> bool:
        return self.cfg.direction in (self.name, "both")

    def configure(self, cfg: FaultConfig) -> None:
        self.cfg = cfg
        self.used = self.used or self.enabled

    def frame(self, data: bytes, now: float) -> bytes:
        c, cfg, rng = self.counts, self.cfg, self.rng
        if not self.enabled:
            return data
        c.frames += 1
        out = b""
        if cfg.garbage and rng.random() < cfg.garbage:
            n = rng.randint(1, cfg.garbage_max)
            out = bytes(rng.randint(1, 255) for _ in range(n)) + b"\x00"
            c.garbage_bursts += 1
            c.garbage_bytes += n
        if cfg.drop and rng.random() < cfg.drop:
            c.dropped += 1
            return out
        if cfg.corrupt:
            buf = bytearray(data)
            flipped = 0
            for i in range(len(buf)):
                if rng.random() < cfg.corrupt:
                    buf[i] ^= 1 << rng.randrange(8)
                    flipped += 1
            if flipped:
                c.corrupted += 1
                c.corrupted_bytes += flipped
                data = bytes(buf)
        copies = 1
        if cfg.dup and rng.random() < cfg.dup:
            c.duplicated += 1
            copies = 2
        if cfg.delay and rng.random() < cfg.delay:
            c.delayed += 1
            self._order += 1
            heapq.heappush(self.held, (now + cfg.delay_ms / 1e3, self._order, data * copies))
            return out
        return out + data * copies

    def due(self, now: float) -> bytes:
        out = b""
        while self.held and self.held[0][0] <= now:
            out += heapq.heappop(self.held)[2]
        return out

    def next_due(self) -> float | None:
        return self.held[0][0] if self.held else None


class FaultyTransport:
    """Wraps a transport and injects the configured faults into whole frames.

    Delayed frames are released by later calls (read_available, read or write), which a
    link calls all the time; reads wait no longer than the next release.
    """

    def __init__(
        self,
        inner: Transport,
        config: FaultConfig,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.inner = inner
        self.config = config
        self._clock = clock
        # One random stream per direction, so tx faults do not depend on rx traffic.
        self._tx = _Injector(config, random.Random(f"{config.seed}:tx"), "tx")
        self._rx = _Injector(config, random.Random(f"{config.seed}:rx"), "rx")
        self.configure(config)
        self._tx_part = bytearray()  # written bytes of an unfinished frame
        self._rx_part = bytearray()  # received bytes of an unfinished frame
        self._rx_out = bytearray()  # faulted bytes ready for the reader
        # Called with every frame the far end sent, before the faults: the MCU's TX line
        # as an instrument sees it, whatever the emulated link loses.
        self.on_rx_frame: Callable[[bytes], None] | None = None

    def configure(self, config: FaultConfig) -> None:
        """Inject ``config`` from now on (a scenario's link event); the random streams,
        the counts and the frames held back go on."""
        self.config = config
        self._tx.configure(config)
        self._rx.configure(config)

    # -- pyserial-like surface --

    @property
    def timeout(self) -> float | None:
        return self.inner.timeout

    @timeout.setter
    def timeout(self, value: float | None) -> None:
        self.inner.timeout = value

    @property
    def in_waiting(self) -> int:
        self._service(self._clock())
        return len(self._rx_out)

    def write(self, data: bytes, /) -> int:
        now = self._clock()
        self._service(now)
        if not self._tx.enabled and not self._tx_part:
            self.inner.write(data)
            return len(data)
        self._tx_part += data
        out = self._frames(self._tx_part, self._tx, now)
        if out:
            self.inner.write(out)
        return len(data)

    def read_available(self, timeout: float) -> bytes:
        deadline = self._clock() + timeout
        first = True  # one read even with timeout 0 (a poll)
        while True:
            now = self._clock()
            self._service(now)
            if self._rx_out:
                out = bytes(self._rx_out)
                self._rx_out.clear()
                return out
            if now >= deadline and not first:
                return b""
            first = False
            wait = max(0.0, deadline - now)
            due = [t for t in (self._tx.next_due(), self._rx.next_due()) if t]
            if due:  # wake up for the next delayed frame
                wait = max(0.0, min(wait, min(due) - now))
            data = read_available(self.inner, wait)
            if data:
                if not self._rx.enabled and not self._rx_part and self.on_rx_frame is None:
                    self._rx_out += data
                else:
                    self._rx_part += data
                    self._rx_out += self._frames(self._rx_part, self._rx, self._clock(),
                                                 self.on_rx_frame)

    def read(self, size: int = 1, /) -> bytes:
        """pyserial semantics: up to size bytes within ``timeout``."""
        t = self.timeout
        deadline = None if t is None else self._clock() + t
        out = bytearray()
        while len(out) < size:
            remaining = 1.0 if deadline is None else deadline - self._clock()
            if remaining < 0:
                break
            chunk = self.read_available(remaining)
            out += chunk
        extra = out[size:]
        if extra:  # keep what the caller did not ask for
            self._rx_out[:0] = extra
        return bytes(out[:size])

    def flush(self) -> None:
        flush = getattr(self.inner, "flush", None)
        if flush is not None:
            flush()

    def close(self) -> None:
        self.inner.close()

    # -- counts --

    def fault_report(self) -> dict[str, dict[str, int]]:
        """Injected counts per direction, for the run's report next to the link stats."""
        return {f"faults_{inj.name}": asdict(inj.counts) for inj in (self._tx, self._rx)
                if inj.used}

    @property
    def tx_counts(self) -> FaultCounts | None:
        return self._tx.counts if self._tx.used else None

    @property
    def rx_counts(self) -> FaultCounts | None:
        return self._rx.counts if self._rx.used else None

    # -- internals --

    def _service(self, now: float) -> None:
        """Release delayed frames that are due."""
        if self._tx.held:
            out = self._tx.due(now)
            if out:
                self.inner.write(out)
        if self._rx.held:
            self._rx_out += self._rx.due(now)

    @staticmethod
    def _frames(part: bytearray, inj: _Injector, now: float,
                tap: Callable[[bytes], None] | None = None) -> bytes:
        """Take the complete frames out of part and pass each through inj (and ``tap``)."""
        out = b""
        while True:
            end = part.find(0)
            if end < 0:
                # A delimiter-free run (line noise) is passed on as one "frame" when long,
                # so the buffer stays bounded.
                if len(part) > 4 * MAX_WIRE:
                    out += inj.frame(bytes(part), now)
                    part.clear()
                return out
            frame = bytes(part[: end + 1])
            del part[: end + 1]
            if tap is not None:
                tap(frame)
            out += inj.frame(frame, now)
