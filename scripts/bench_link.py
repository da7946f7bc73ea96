#!/usr/bin/env python3
"""Benchmark of the Python link codec, and the wire-time table of docs/protocol.md.

    .venv/bin/python scripts/bench_link.py [--frames N] [--repeats R]

Prints frames per second (median of R repeats, one core) for encoding SENSOR and ACTUATE
frames, decoding them one frame at a time through the streaming decoder (as the link
does), and decoding a long stream in one feed; then each frame's wire time per baud rate.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil_bench.link.protocol import (  # noqa: E402
    Actuate,
    Message,
    MsgType,
    Sensor,
    StreamDecoder,
    encode_frame,
    wire_len,
    wire_time_s,
)

BAUDS = (115_200, 250_000, 500_000, 1_000_000)
PERIOD_S = 0.010


def rate(fn: Callable[[], int], repeats: int) -> float:
    """Median items/s of fn() (which returns how many items it processed)."""
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def bench_message(name: str, make: Callable[[int], Message], n: int, repeats: int) -> None:
    msgs = [make(k) for k in range(n)]
    wires = [encode_frame(m, k) for k, m in enumerate(msgs)]
    stream = b"".join(wires)

    def encode() -> int:
        for k, m in enumerate(msgs):
            encode_frame(m, k)
        return n

    def decode_frames() -> int:
        dec = StreamDecoder()
        got = 0
        for w in wires:
            got += len(dec.feed(w))
        assert got == n and dec.counts.errors == 0
        return n

    def decode_stream() -> int:
        dec = StreamDecoder()
        assert len(dec.feed(stream)) == n
        return n

    enc, dec1, decs = (rate(f, repeats) for f in (encode, decode_frames, decode_stream))
    both = 1.0 / (1.0 / enc + 1.0 / dec1)
    print(
        f"{name:8s} encode {enc:>9,.0f}/s   decode {dec1:>9,.0f}/s (frame by frame)"
        f"   {decs:>9,.0f}/s (one stream)   encode+decode {both:>9,.0f}/s"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)

    print(f"Python {sys.version.split()[0]}, {args.frames:,} frames, median of {args.repeats}")
    bench_message(
        "SENSOR",
        lambda k: Sensor(k * 10_000, k % 2000 - 1000, 300 - k % 600, 16384, k, -k),
        args.frames,
        args.repeats,
    )
    bench_message(
        "ACTUATE",
        lambda k: Actuate(
            k & 0xFFFF, k % 32767, -(k % 32767), 1, 60_000 + k % 1000, 0.01 * (k % 100), -2.5, 0.125
        ),
        args.frames,
        args.repeats,
    )

    print("\nwire time per frame (8N1, 10 bits per byte)")
    types = [MsgType.HELLO_REQ, MsgType.HELLO, MsgType.SENSOR, MsgType.ACTUATE, MsgType.STATUS]
    head = "".join(f"{t.name:>12s}" for t in types)
    print(f"{'baud':>10s}{head}{'SENSOR+ACT':>12s}{'of T=10ms':>11s}")
    print(
        f"{'bytes':>10s}"
        + "".join(f"{wire_len(t):>12d}" for t in types)
        + f"{wire_len(MsgType.SENSOR) + wire_len(MsgType.ACTUATE):>12d}"
    )
    for baud in BAUDS:
        cells = "".join(f"{wire_time_s(wire_len(t), baud) * 1e3:>9.3f} ms" for t in types)
        rnd = wire_time_s(wire_len(MsgType.SENSOR) + wire_len(MsgType.ACTUATE), baud)
        print(f"{baud:>10,d}{cells}{rnd * 1e3:>9.3f} ms{rnd / PERIOD_S:>10.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
