"""A sweep's results: one row per point in DIR/results.parquet, appended as points finish.

Each finished batch is written at once as a small Parquet file of its own in DIR/.journal/
(a temporary file renamed into place); every COMPACT_S, and at the end, the journal is folded
into results.parquet (rewritten whole, renamed into place) and emptied. So results.parquet
is always a complete Parquet file, and a killed sweep loses no finished point: what is not
yet in results.parquet is in the journal, which the next run (resume) folds in first. The
work per batch stays small however large the sweep grows."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from hil_bench.errors import StorageError
from hil_bench.sweep.spec import Point

RESULTS_FILE = "results.parquet"
JOURNAL_DIR = ".journal"
COMPACT_S = 5.0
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
    fw = (summary or {}).get("firmware") or {}
    if fw:  # what ran, of the nested block: ours or foreign, and the mode its HELLO gave
        out["firmware.kind"], out["firmware.mode"] = fw.get("kind"), fw.get("mode")
    out["error"] = error
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in out.items()}


def read_part(path: Path) -> pa.Table:
    """results.parquet or a journal part; a damaged one (cut short, overwritten) is refused
    whole, naming it: nothing is dropped or rewritten until the user has looked at it."""
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise StorageError(f"{path}: damaged ({e}): move it out of the sweep's directory "
                           "(its points are then computed again), or give --no-resume"
                           ) from None


class ResultStore:
    def __init__(self, path: Path, load: bool = True) -> None:
        """The results at ``path`` and its journal; with ``load`` False, an empty store
        (what was there is deleted)."""
        self.path = path
        self.journal = path.parent / JOURNAL_DIR
        self.table: pa.Table | None = None
        self._parts: list[Path] = []
        self._last = -COMPACT_S  # the first batch goes straight into the file
        if not load:
            self.clear()
            return
        if path.exists():
            self.table = read_part(path)
        parts = sorted(self.journal.glob("part-*.parquet"))
        for part in parts:  # a killed sweep's batches
            self._add(read_part(part))
        self._parts = parts
        if parts:
            self.compact()

    def point_ids(self) -> set[str]:
        if self.table is None:
            return set()
        return set(self.table.column("point_id").to_pylist())

    def clear(self) -> None:
        self.table = None
        self.path.unlink(missing_ok=True)
        for part in self.journal.glob("part-*.parquet"):
            part.unlink()
        self._parts = []

    def append(self, rows: list[dict[str, Any]]) -> None:
        """The rows on disk now (a journal part); folded into the file every COMPACT_S."""
        keys = list(dict.fromkeys(k for r in rows for k in r))  # every row's, not the first's
        new = pa.Table.from_pylist([{k: r.get(k) for k in keys} for r in rows])
        self._add(new)
        self.journal.mkdir(exist_ok=True)
        part = self.journal / f"part-{time.time_ns()}-{os.getpid()}.parquet"
        self._write(new, part)
        self._parts.append(part)
        if time.monotonic() - self._last >= COMPACT_S:
            self.compact()

    def compact(self) -> None:
        """results.parquet from everything so far; the journal's parts are then redundant."""
        if self.table is not None:
            self._write(self.table, self.path)
        for part in self._parts:
            part.unlink(missing_ok=True)
        self._parts = []
        self._last = time.monotonic()

    def _add(self, new: pa.Table) -> None:
        self.table = new if self.table is None else pa.concat_tables(
            [self.table, new], promote_options="permissive")

    def _write(self, table: pa.Table, path: Path) -> None:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            pq.write_table(table, tmp)
            os.replace(tmp, path)
        except OSError as e:
            tmp.unlink(missing_ok=True)
            raise StorageError(f"{path}: {e.strerror or e}") from None

    @property
    def rows(self) -> int:
        return 0 if self.table is None else self.table.num_rows
