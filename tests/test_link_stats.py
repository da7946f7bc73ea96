"""Sequence tracking and round-trip statistics."""

from __future__ import annotations

from hil_bench.link import RttTracker, SeqTracker, format_report


def feed(seqs: list[int], window: int = 256) -> tuple[SeqTracker, list[str]]:
    t = SeqTracker(window)
    return t, [t.update(s) for s in seqs]


def test_in_order_and_wrap() -> None:
    t, v = feed([65534, 65535, 0, 1])
    assert v == ["ok"] * 4 and (t.gaps, t.duplicates, t.late) == (0, 0, 0)


def test_gap_counts_missing_frames() -> None:
    t, v = feed([1, 2, 5, 6, 65535 & 0xFFFF])
    assert v[:4] == ["ok", "ok", "gap", "ok"]
    assert t.gaps == 2


def test_gap_across_wrap() -> None:
    t, v = feed([65534, 1])
    assert v == ["ok", "gap"] and t.gaps == 2


def test_duplicate_and_old_duplicate() -> None:
    t, v = feed([1, 2, 2, 3, 1])
    assert v == ["ok", "ok", "duplicate", "ok", "duplicate"]
    assert t.duplicates == 2 and t.gaps == 0


def test_late_frame_fills_its_gap() -> None:
    t, v = feed([1, 3, 4, 2, 2, 5])
    assert v == ["ok", "gap", "ok", "late", "duplicate", "ok"]
    assert (t.gaps, t.late, t.duplicates) == (0, 1, 1)


def test_far_behind_is_a_restart() -> None:
    t, v = feed([5000, 5001, 0, 1, 2])
    assert v == ["ok", "ok", "reset", "ok", "ok"]
    assert t.resets == 1 and t.duplicates == 0


def test_gap_memory_is_bounded() -> None:
    t, _ = feed([0, 30000], window=16)
    assert t.gaps == 29999 and len(t._missing) == 16
    for s in range(30001, 30100):
        t.update(s)
    assert not t._missing  # forgotten once out of the window


def test_rtt_matching() -> None:
    r = RttTracker(pending=4)
    r.sent(1, 10.0)
    r.sent(2, 10.5)
    assert r.answered(1, 10.002) is not None
    assert r.answered(1, 10.003) is None  # duplicate reply: no second sample
    for s in range(3, 10):
        r.sent(s, 11.0)
    assert r.answered(2, 12.0) is None  # forgotten: too many pending
    s = r.summary_ms()
    assert s["rtt_n"] == 1 and abs(s["rtt_median_ms"] - 2.0) < 1e-9
    assert RttTracker().summary_ms() == {"rtt_n": 0}


def test_format_report() -> None:
    text = format_report({"link": {"frames_ok": 3, "rtt_median_ms": 0.25}, "faults_tx": {}})
    assert text.splitlines()[0] == "link: frames_ok=3 rtt_median_ms=0.250"
