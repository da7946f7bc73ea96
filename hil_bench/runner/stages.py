"""Where the bench's time goes in each step: one duration per stage and step.

The loop stamps the clock between its stages; an endpoint over a link splits its own two
calls further (encode and write of the SENSOR; the wait for the ACTUATE and the decoding
of what came meanwhile). The durations go into a preallocated flat array (no allocation
per step but the floats themselves); a run longer than CAPACITY steps keeps its last
CAPACITY. ``summary()`` gives each stage's median, p99 and max in microseconds, the
figures `hil-bench bench --only rates` prints (docs/bench.md, "Where the microseconds go").
"""

from __future__ import annotations

import array
import math

import numpy as np

# In the order of a step: the plant's sensors and recorded columns, the SENSOR's encoding
# and write, the plant's integration, the wait for the ACTUATE (the MCU's time and the
# link's), decoding what arrived, the row's recording.
STAGES = ("sense", "encode", "write", "integrate", "wait", "decode", "record")
CAPACITY = 1 << 17  # steps kept (2 min at 1 kHz): 3.7 MB of float32
_N = len(STAGES)
SENSE, ENCODE, WRITE, INTEGRATE, WAIT, DECODE, RECORD = range(_N)


class StageTimes:
    """Per step, the seconds each stage took (NaN where an endpoint has no such stage)."""

    def __init__(self, steps: int) -> None:
        self.capacity = max(1, min(steps, CAPACITY))
        self._a = array.array("f", bytes(4 * _N * self.capacity))
        self.steps = 0  # steps stamped (all of them, also those the ring forgot)

    def put(self, k: int, stage: int, seconds: float) -> None:
        self._a[(k % self.capacity) * _N + stage] = seconds

    def done(self, k: int) -> None:
        self.steps = k + 1

    def summary(self) -> dict[str, dict[str, float]]:
        """{stage: {p50, p99, max}} in microseconds over the steps kept; stages no step
        had are left out."""
        n = min(self.steps, self.capacity)
        if n == 0:
            return {}
        a = np.frombuffer(self._a, dtype=np.float32)[: n * _N].reshape(n, _N) * 1e6
        out = {}
        for j, name in enumerate(STAGES):
            col = a[:, j][np.isfinite(a[:, j])]
            if col.size:
                out[name] = {"p50": float(np.median(col)), "p99": float(np.percentile(col, 99)),
                             "max": float(col.max())}
        return out


def stamp(st: StageTimes, k: int, t: tuple[float, float, float, float, float, float],
          io: tuple[float, float] | None, skipped: bool) -> None:
    """Step k's stages from the loop's clock stamps ``t`` (before the sensors, after them,
    after the submit, after the integration, after the collect, after the record) and the
    endpoint's own split ``io`` (its write and its decoding; None without a link). A
    skipped step has no submit and no collect."""
    nan = math.nan
    put = st.put
    put(k, SENSE, t[1] - t[0])
    put(k, INTEGRATE, t[3] - t[2])
    put(k, RECORD, t[5] - t[4])
    if skipped or io is None:
        put(k, ENCODE, nan)
        put(k, WRITE, nan)
        put(k, DECODE, nan)
        put(k, WAIT, nan if skipped else t[4] - t[3])
    else:
        write, decode = io
        put(k, ENCODE, t[2] - t[1] - write)
        put(k, WRITE, write)
        put(k, DECODE, decode)
        put(k, WAIT, t[4] - t[3] - decode)
    st.done(k)
