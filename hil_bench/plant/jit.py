"""Compile the plant's inner loop with numba when it is installed: the same Python source,
run as machine code (the physics keeps one definition). HIL_BENCH_NO_JIT=1 runs it as
plain Python, as does a machine without numba."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

try:
    if os.environ.get("HIL_BENCH_NO_JIT"):
        raise ImportError("disabled by HIL_BENCH_NO_JIT")
    import numba

    def jit(fn: F) -> F:
        return numba.njit(cache=True)(fn)  # type: ignore[no-any-return]

    ENABLED = True
except ImportError:

    def jit(fn: F) -> F:
        return fn

    ENABLED = False

