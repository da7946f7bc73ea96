"""hil-bench: hardware-in-the-loop bench for TWPTR firmware.

``hil_bench.run(scenario, target=..., ...)`` runs one experiment (docs/api.md).
"""

from hil_bench.api import Result, run
from hil_bench.errors import RunError, UserError

__version__ = "0.1.0"
__all__ = ["Result", "RunError", "UserError", "run"]
