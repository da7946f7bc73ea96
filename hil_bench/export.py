"""A run's columns as Parquet or CSV, for pandas, polars, pyarrow and PlotJuggler.

One writer for ``hil-bench export RUN_DIR`` and ``Result.to_parquet``/``to_csv``:

- Parquet: one column per recorded column, its numpy type kept (float32 stays float32, so
  every value is the recorded one to the bit). Each field's metadata holds ``unit`` (the
  bracketed part of its meaning in records.COLUMNS, "" when it has none) and ``meaning``;
  the schema's metadata holds ``hil_bench.scenario``, ``hil_bench.target``,
  ``hil_bench.controller`` and ``hil_bench.summary`` (the whole summary as JSON).
- CSV: a header row of the column names, then one row per sample; floats written as the
  shortest text that reads back as the same float64 (float32 columns widened first, which
  is exact), NaN as an empty field. pandas and PlotJuggler read it without options. The
  units and the run's identity go to a second file beside it, ``FILE-metadata.json`` (the
  name CSV on the Web gives a CSV's metadata): ``columns`` (name, dtype, unit, meaning) and
  ``metadata`` (the Parquet schema's).

A file is written under a temporary name in its directory and then linked (or, with
``force``, renamed) into place, so an interrupted export never leaves half a file under the
final name, and an existing file is never replaced without ``force``.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hil_bench.errors import RunError, StorageError, UserError
from hil_bench.records import ARRAYS_FILE, COLUMNS, _clean, load_arrays
from hil_bench.rundir import CSV_METADATA_SUFFIX, EXPORT_FILES, SUMMARY_FILE, create_parents

FORMATS = tuple(EXPORT_FILES)
MEANINGS = {name: meaning for name, _, meaning in COLUMNS}
_UNIT = re.compile(r"\[([^\[\]]*)\]")
IDENTITY = ("scenario", "target", "controller")  # summary keys also in the metadata alone


def unit(meaning: str) -> str:
    """The unit in a column's meaning: its last bracketed part ("" when it has none).
    "duty acting over [t_k, t_k+1), left [Q15]" -> "Q15"."""
    found = _UNIT.findall(meaning)
    return found[-1] if found else ""


def default_out(run_dir: Path, fmt: str) -> Path:
    return run_dir / EXPORT_FILES[fmt]


def table(arr: np.ndarray, summary: dict[str, Any] | None) -> Any:
    """The pyarrow Table of ``arr``'s columns (every one the array has, in its order), with
    each field's unit and meaning and the run's identity in the schema's metadata."""
    import pyarrow as pa

    fields, columns = [], []
    for name in arr.dtype.names:
        meaning = MEANINGS.get(name, "")
        col = pa.array(np.ascontiguousarray(arr[name]))
        fields.append(pa.field(name, col.type, metadata={"unit": unit(meaning),
                                                         "meaning": meaning}))
        columns.append(col)
    return pa.Table.from_arrays(columns, schema=pa.schema(fields, metadata=_metadata(summary)))


def _metadata(summary: dict[str, Any] | None) -> dict[str, str]:
    s = _clean(summary or {})
    meta = {f"hil_bench.{k}": "" if s.get(k) is None else str(s[k]) for k in IDENTITY}
    meta["hil_bench.summary"] = json.dumps(s if summary is not None else None)
    return meta


def write(arr: np.ndarray, summary: dict[str, Any] | None, path: Path | str, fmt: str,
          force: bool = False) -> Path:
    """Write ``arr`` (valid rows) as ``fmt`` to ``path``; an existing file is a UserError
    unless ``force``. Returns the path written."""
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt}: not one of {', '.join(FORMATS)}")
    path = Path(path)
    targets = outputs(path, fmt)
    for p in targets:
        check_target(p, force)
    create_parents(path)
    t = table(arr, summary)
    if fmt == "parquet":
        _place([(path, lambda tmp: _write_parquet(t, tmp))], force)
    else:  # the metadata named first: a CSV under its final name has its units beside it
        _place([(targets[1], lambda tmp: tmp.write_text(_csv_metadata(t, path))),
                (path, lambda tmp: _write_csv(t, tmp))], force)
    return path


def outputs(path: Path, fmt: str) -> list[Path]:
    """The files an export to ``path`` writes: the CSV's metadata file beside a CSV."""
    return [path] + ([path.with_name(path.name + CSV_METADATA_SUFFIX)] if fmt == "csv" else [])


def check_target(path: Path, force: bool) -> None:
    """An output file that may be written: not a directory, and new unless ``force``."""
    if path.is_dir():
        raise UserError(f"--out {path}: is a directory; give a file name")
    if path.exists() and not force:
        raise _exists(path)


def _exists(path: Path) -> UserError:
    return UserError(f"--out {path}: exists; give a new file (or --force to replace it)")


def _write_parquet(t: Any, tmp: Path) -> None:
    import pyarrow.parquet as pq

    pq.write_table(t, tmp)


def _write_csv(t: Any, tmp: Path) -> None:
    """Header names unquoted (pyarrow would quote them); float32 widened to float64 so that
    the shortest text of each value reads back as that value; NaN an empty field, which
    pandas reads as NaN and PlotJuggler skips (its loader takes a column's type from its
    first value, and would take "nan" for text)."""
    import pyarrow as pa
    import pyarrow.compute as pac
    import pyarrow.csv as pc

    def plain(c: Any) -> Any:
        if not pa.types.is_floating(c.type):
            return c
        c = c.cast(pa.float64())
        return pac.if_else(pac.is_nan(c), pa.scalar(None, pa.float64()), c)

    plain_t = pa.Table.from_arrays([plain(c) for c in t.columns], names=t.column_names)
    with tmp.open("wb") as fh:
        fh.write((",".join(t.column_names) + "\n").encode())
        pc.write_csv(plain_t, fh, pc.WriteOptions(include_header=False, quoting_style="none"))


def _csv_metadata(t: Any, path: Path) -> str:
    columns = [{"name": f.name, "dtype": str(f.type),
                "unit": f.metadata[b"unit"].decode(), "meaning": f.metadata[b"meaning"].decode()}
               for f in t.schema]
    meta = {k.decode(): v.decode() for k, v in t.schema.metadata.items()}
    meta["hil_bench.summary"] = json.loads(meta["hil_bench.summary"])
    return json.dumps({"url": path.name, "columns": columns, "metadata": meta}, indent=2) + "\n"


def _place(files: list[tuple[Path, Callable[[Path], Any]]], force: bool) -> None:
    """Fill a temporary file beside each path, then give each its name: a hard link, which
    fails if the name is taken (no race with a file made meanwhile), or a rename with
    ``force``. The temporary files go in every case, Ctrl-C included, and so do the names
    given before a failure: the files appear together or not at all."""
    tmps: list[Path] = []
    named: list[Path] = []
    path = files[0][0]  # the file under way, for the error line
    try:
        for path, fill in files:
            tmps.append(_temp(path))
            fill(tmps[-1])
        for (path, _), tmp in zip(files, tmps, strict=True):
            if force:
                os.replace(tmp, path)
            else:
                os.link(tmp, path)
            named.append(path)
    except BaseException as e:
        for path in named:
            path.unlink(missing_ok=True)
        if isinstance(e, FileExistsError):
            raise _exists(path) from None
        if isinstance(e, OSError):
            raise StorageError(f"{path}: {e.strerror or e}") from None
        raise
    finally:
        for tmp in tmps:
            tmp.unlink(missing_ok=True)


def _temp(path: Path) -> Path:
    try:
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise StorageError(f"{path}: {e.strerror}") from None
    os.close(fd)
    return Path(name)


def load_run(run_dir: Path) -> tuple[np.ndarray, dict[str, Any] | None]:
    """A run directory's valid rows and its summary (None when the run wrote none: killed).
    Not a run directory, a damaged arrays file (also one cut short: an export of part of a
    recording would pass for the whole) or an unreadable summary: one line naming it."""
    check_run_dir(run_dir)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        arr = load_arrays(run_dir)
    cut = [w for w in caught if "cut short" in str(w.message)]
    if cut:
        raise RunError(f"{cut[0].message}; not exported")
    return arr, _summary(run_dir / SUMMARY_FILE)


def check_run_dir(run_dir: Path) -> None:
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: not a directory (give a run directory)")
    if not (run_dir / ARRAYS_FILE).is_file():
        raise UserError(f"{run_dir}: not a run directory (it has no {ARRAYS_FILE})")


def _summary(path: Path) -> dict[str, Any] | None:
    try:
        s = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except OSError as e:
        raise RunError(f"{path}: cannot read it: {e.strerror}") from None
    except ValueError as e:
        raise RunError(f"{path}: not a readable summary ({e})") from None
    if not isinstance(s, dict):
        raise RunError(f"{path}: not a readable summary (not a JSON object)")
    return s


def export_run(run_dir: Path, fmt: str, out: Path | None = None,
               force: bool = False) -> Path:
    """``hil-bench export``: ``run_dir``'s recording as ``fmt`` at ``out`` (default
    ``run_dir/arrays.parquet`` or ``arrays.csv``). The output is checked before the
    recording is read."""
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt}: not one of {', '.join(FORMATS)}")
    check_run_dir(run_dir)
    out = out if out is not None else default_out(run_dir, fmt)
    for p in outputs(out, fmt):
        check_target(p, force)
    arr, summary = load_run(run_dir)
    return write(arr, summary, out, fmt, force)
