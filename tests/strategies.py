"""Hypothesis strategies for protocol messages, shared by the Python and the C tests."""

from hypothesis import strategies as st

from hil_bench.link import protocol as p

i16, u16 = st.integers(-(2**15), 2**15 - 1), st.integers(0, 2**16 - 1)
i32, u32, u8 = st.integers(-(2**31), 2**31 - 1), st.integers(0, 2**32 - 1), st.integers(0, 255)
f32 = st.floats(width=32, allow_nan=False)  # the wire carries float32: these round-trip
messages = st.one_of(
    st.just(p.HelloRequest()),
    st.just(p.StatusRequest()),
    st.just(p.Stop()),
    st.builds(p.Hello, u8, u32, u32, u32, u8),
    st.builds(p.Sensor, u32, i16, i16, i16, i32, i32),
    st.builds(p.Actuate, u16, i16, i16, u8, u32, f32, f32, f32),
    st.builds(p.Status, u8, u32, u32, u32, u32, u32, u8, u16),
)
