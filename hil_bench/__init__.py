"""hil-bench: hardware-in-the-loop bench for TWPTR firmware.

``hil_bench.run(scenario, target=..., ...)`` runs one experiment (docs/api.md).
"""

from typing import Any

from hil_bench.errors import RunError, UserError

__version__ = "0.1.0"
__all__ = ["Result", "RunError", "UserError", "run"]


def __getattr__(name: str) -> Any:
    """``run`` and ``Result`` load the API (numpy, the plant) on first use, so that the
    command line starts fast."""
    if name in ("run", "Result"):
        from hil_bench import api

        return getattr(api, name)
    raise AttributeError(f"module 'hil_bench' has no attribute {name!r}")
