"""Where the project's parts live: the one definition of the project root and its folders."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = ROOT / "config"
SCENARIO_DIR = CONFIG_DIR / "scenarios"
FIRMWARE_DIR = ROOT / "firmware"
SIM_DIR = ROOT / "sim"
DOCS_DIR = ROOT / "docs"


def rel(path: Path) -> str:
    """A path as the user knows it: relative to the project root when inside it."""
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)

# The protocol's golden frames (docs/protocol.md, section 7): package data, so that an
# installed hil-bench has them for check-fw; the Python and C tests read the same file.
PROTO_VECTORS = Path(__file__).resolve().parent / "link" / "frames.json"
