"""Hypothesis strategies for protocol messages, shared by the Python and the C tests."""

from hypothesis import strategies as st

from hil_bench.link import protocol as p
from hil_bench.link.messages import MESSAGES

i16, u16 = st.integers(-(2**15), 2**15 - 1), st.integers(0, 2**16 - 1)
i32, u32, u8 = st.integers(-(2**31), 2**31 - 1), st.integers(0, 2**32 - 1), st.integers(0, 255)
f32 = st.floats(width=32, allow_nan=False)  # the wire carries float32: these round-trip
WIRE = {"u8": u8, "u16": u16, "i16": i16, "u32": u32, "i32": i32, "f32": f32}
# Every message type of the table, each field over its wire type's whole range.
messages = st.one_of(
    *[
        st.builds(getattr(p, m.cls), *[WIRE[f.wire] for f in m.wire_fields()])
        for m in MESSAGES
    ]
)
