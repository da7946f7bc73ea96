"""A sweep's results: one row per point in DIR/results.parquet, appended as points finish.
The file is rewritten whole after each batch (a temporary file renamed into place), so it is
always a complete Parquet file: a killed sweep's file is readable and holds every point that
had finished."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from hil_bench.errors import StorageError
from hil_bench.sweep.spec import Point

RESULTS_FILE = "results.parquet"
SKIP = {"firmware", "mcu_status", "faults", "recording"}  # nested or per-machine: not columns


def row(p: Point, summary: dict[str, Any] | None, error: str = "") -> dict[str, Any]:
    """A point's row: its id, grid values, seed, every scalar of its summary, the error."""
    out: dict[str, Any] = {"point_id": p.point_id, **p.values, "seed": p.seed}
    for key, value in (summary or {}).items():
        if key in SKIP or key in out:
            continue
        if isinstance(value, dict):
            for sub, v in value.items():
                if not isinstance(v, dict | list):
                    out[f"{key}.{sub}"] = v
        elif not isinstance(value, list):
            out[key] = value
    out["error"] = error
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in out.items()}


class ResultStore:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.table: pa.Table | None = pq.read_table(path) if path.exists() else None

    def point_ids(self) -> set[str]:
        if self.table is None:
            return set()
        return set(self.table.column("point_id").to_pylist())

    def clear(self) -> None:
        self.table = None
        self.path.unlink(missing_ok=True)

    def append(self, rows: list[dict[str, Any]]) -> None:
        new = pa.Table.from_pylist(rows)
        self.table = new if self.table is None else pa.concat_tables(
            [self.table, new], promote_options="permissive")
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            pq.write_table(self.table, tmp)
            os.replace(tmp, self.path)
        except OSError as e:
            tmp.unlink(missing_ok=True)
            raise StorageError(f"{self.path}: {e.strerror or e}") from None

    @property
    def rows(self) -> int:
        return 0 if self.table is None else self.table.num_rows
