"""Link statistics: sequence gaps, duplicates, late frames and round-trip times."""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from hil_bench.link.protocol import DecodeCounts

SEQ_MOD = 1 << 16


class SeqTracker:
    """Classifies received header seqs of one direction (they count up by 1 and wrap).

    A jump forward counts the skipped seqs as gaps (missing). A seq behind the newest one
    is "late" if it fills a recorded gap (the gap is then no longer counted: it was
    reordered, not lost), else a duplicate. Gaps are remembered for ``window`` seqs; a seq
    further behind than that means the sender restarted (an MCU reset): "reset", and the
    count starts again from it.
    """

    def __init__(self, window: int = 256) -> None:
        self.window = window
        self.newest: int | None = None
        self.gaps = 0
        self.duplicates = 0
        self.late = 0
        self.resets = 0
        self._missing: set[int] = set()

    def update(self, seq: int) -> str:
        """Record seq; return "ok", "gap", "late", "duplicate" or "reset"."""
        if self.newest is None:
            self.newest = seq
            return "ok"
        ahead = (seq - self.newest) % SEQ_MOD
        if ahead == 0:
            self.duplicates += 1
            return "duplicate"
        if ahead < SEQ_MOD // 2:
            skipped = ahead - 1
            self.gaps += skipped
            if skipped:
                for k in range(max(1, ahead - self.window), ahead):
                    self._missing.add((self.newest + k) % SEQ_MOD)
            self.newest = seq
            if self._missing:
                self._forget_old()
            return "gap" if skipped else "ok"
        if seq in self._missing:
            self._missing.discard(seq)
            self.gaps -= 1
            self.late += 1
            return "late"
        if SEQ_MOD - ahead > self.window:  # far behind: the sender restarted (a reset)
            self.restart(seq)
            return "reset"
        self.duplicates += 1
        return "duplicate"

    def restart(self, seq: int) -> None:
        """The sender says it restarted (HELLO with seq 0): track again from seq."""
        if self.newest is not None:
            self.resets += 1
        self.newest = seq
        self._missing.clear()

    def _forget_old(self) -> None:
        assert self.newest is not None
        old = [m for m in self._missing if (self.newest - m) % SEQ_MOD > self.window]
        for m in old:
            self._missing.discard(m)


class RttTracker:
    """Round-trip times of SENSOR -> ACTUATE, matched by seq (the newest ``keep`` kept)."""

    def __init__(self, keep: int = 10_000, pending: int = 1024) -> None:
        self._sent: dict[int, float] = {}
        self._pending = pending
        self.samples: deque[float] = deque(maxlen=keep)

    def sent(self, seq: int, t: float) -> None:
        self._sent[seq] = t
        if len(self._sent) > self._pending:  # unanswered: forget the oldest
            del self._sent[next(iter(self._sent))]

    def answered(self, seq: int, t: float) -> float | None:
        """Record the answer to seq; its RTT [s], or None if seq was not (or no longer)
        pending, e.g. a duplicate reply."""
        t0 = self._sent.pop(seq, None)
        if t0 is None:
            return None
        rtt = t - t0
        self.samples.append(rtt)
        return rtt

    def summary_ms(self) -> dict[str, float | int]:
        n = len(self.samples)
        if n == 0:
            return {"rtt_n": 0}
        a = np.fromiter(self.samples, dtype=float, count=n) * 1e3
        p50, p99 = np.percentile(a, [50, 99])
        return {
            "rtt_n": n,
            "rtt_min_ms": float(a.min()),
            "rtt_median_ms": float(p50),
            "rtt_p99_ms": float(p99),
            "rtt_max_ms": float(a.max()),
        }


@dataclass(slots=True)
class LateReply:
    """A deadline miss as the bench measured it, on its clock (perf_counter s); whose
    lateness it was is decided from these by runner/summary.py's ``attribute``."""

    k: int  # the sample
    seq: int  # its SENSOR's seq
    sent: float  # when the SENSOR went out
    reply_by: float  # the pacer's deadline for the answer
    gave_up: float  # when the bench stopped waiting (past reply_by: how late it looked)
    answered: float | None = None  # when its ACTUATE came after all (None: never)
    cycles: int | None = None  # that ACTUATE's control step [MCU cycles]
    vmcu_behind_ms: float = 0.0  # how far the virtual MCU's clock fell behind meanwhile


@dataclass(frozen=True, slots=True)
class LinkStats:
    """A snapshot of one link end's receive side (and what it sent)."""

    frames_ok: int
    crc_errors: int
    framing_errors: int
    oversize_errors: int
    unknown_types: int
    seq_gaps: int
    duplicates: int
    late: int
    seq_resets: int
    frames_sent: int
    frames_resent: int  # of frames_sent: the same frame again (same seq), after no answer
    bytes_sent: int
    bytes_received: int

    @classmethod
    def collect(
        cls,
        counts: DecodeCounts,
        seq: SeqTracker,
        sent: int,
        resent: int,
        tx_bytes: int,
        rx_bytes: int,
    ) -> LinkStats:
        return cls(
            frames_ok=counts.frames_ok,
            crc_errors=counts.crc_errors,
            framing_errors=counts.framing_errors,
            oversize_errors=counts.oversize_errors,
            unknown_types=counts.unknown_types,
            seq_gaps=seq.gaps,
            duplicates=seq.duplicates,
            late=seq.late,
            seq_resets=seq.resets,
            frames_sent=sent,
            frames_resent=resent,
            bytes_sent=tx_bytes,
            bytes_received=rx_bytes,
        )

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def format_report(report: dict[str, dict[str, float | int]]) -> str:
    """One line per section: "link: frames_ok=... | faults tx: drop=..." style text."""
    lines = []
    for section, values in report.items():
        items = " ".join(
            f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items()
        )
        lines.append(f"{section}: {items}")
    return "\n".join(lines)
