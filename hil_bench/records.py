"""Run recordings: one structured numpy array per run, written as the run goes.

``arrays.npy`` is a numpy .npy file of a structured array with one row per sample. It grows
as the run goes, a chunk of CHUNK_ROWS rows at a time: each chunk's disk space is allocated
(posix_fallocate) before the file's header says it is there and before any row goes into it
through the memory map, so a full disk is an OSError at a chunk boundary, never a SIGBUS on a
page of a sparse file. Each row is written whole, ``valid`` included: a run that crashes or is
interrupted leaves a loadable file whose valid rows are everything recorded (at most one
chunk of unused rows more); ``close`` cuts the file to exactly the rows written.
``load_arrays`` returns the valid rows.
"""

from __future__ import annotations

import json
import math
import operator
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from hil_bench.errors import RunError, StorageError
from hil_bench.rundir import NEW_PREFIX, create_parents, write_text

ARRAYS_FILE = "arrays.npy"
FLUSH_EVERY = 25  # rows between hand-overs to a streaming rerun recorder (it batches further)

# (name, dtype, unit/meaning) - the recording's columns; docs/bench.md's table is
# columns_markdown() (tests/test_docs.py holds them equal)
COLUMNS: list[tuple[str, str, str]] = [
    ("k", "i4", "sample index"),
    ("t", "f8", "plant time t_k [s]"),
    ("x", "f8", "plant axle position [m]"),
    ("pitch", "f8", "plant pitch [rad]"),
    ("speed", "f8", "plant axle speed [m/s]"),
    ("pitch_rate", "f8", "plant pitch rate [rad/s]"),
    ("i_l", "f8", "motor current left [A]"),
    ("i_r", "f8", "motor current right [A]"),
    ("motor_torque", "f8", "summed motor torque acting at t_k [N m]"),
    ("lean_torque", "f8", "rider lean torque on the body [N m]"),
    ("push_force", "f8", "push on the body [N]"),
    ("active_faults", "u2", "bits of the plant faults and link events active at t_k "
     "(docs/faults.md)"),
    ("gyro", "i2", "raw gyro [LSB]"),
    ("acc_x", "i2", "raw accelerometer x [LSB]"),
    ("acc_z", "i2", "raw accelerometer z [LSB]"),
    ("enc_l", "i4", "raw encoder left [counts]"),
    ("enc_r", "i4", "raw encoder right [counts]"),
    ("duty_l", "i2", "duty commanded from sample k, left [Q15]"),
    ("duty_r", "i2", "duty commanded from sample k, right [Q15]"),
    ("duty_act_l", "i2", "duty acting over [t_k, t_k+1), left [Q15]"),
    ("duty_act_r", "i2", "duty acting over [t_k, t_k+1), right [Q15]"),
    ("flags", "u1", "controller flags of the step (balancing 1, saturated 2, tilt cutoff 4); "
     "the failsafe bit 8 is never set here: ACTUATE does not carry it, only STATUS"),
    ("est_pitch", "f4", "controller pitch estimate [rad]"),
    ("est_rate", "f4", "controller pitch rate [rad/s]"),
    ("est_speed", "f4", "controller axle speed [m/s]"),
    ("accel_des", "f4", "desired pitch acceleration [rad/s^2]"),
    ("tau_mpc", "f4", "upper layer torque [N m]"),
    ("h_hat", "f4", "TDC estimate [rad/s^2]"),
    ("tau_cmd", "f4", "torque demand after TDC and limits [N m]"),
    ("i_cmd", "f4", "current demand per wheel [A]"),
    ("v_cmd", "f4", "voltage demand per wheel [V]"),
    ("i_obs", "f4", "controller's observed current per wheel at t_k [A] (NaN unless [lower] "
     "current = 'observed'; NaN in HIL: ACTUATE does not carry it)"),
    ("fw_cycles", "u4", "control-step cycles on the MCU (0 in SIL)"),
    ("rtt_ms", "f4", "SENSOR -> ACTUATE round trip [ms] (NaN in SIL)"),
    ("lateness_us", "f4", "step start after its deadline [us] (NaN in SIL)"),
    ("missed", "u1", "1: reply missed its deadline, last command held"),
    ("valid", "u1", "1: row written"),
]
DTYPE = np.dtype([(n, t) for n, t, _ in COLUMNS])


NAMES = tuple(DTYPE.names)
_ROW = operator.itemgetter(*NAMES)  # a row dict -> its values in COLUMNS order


CHUNK_ROWS = 1024  # rows the arrays file grows by (160 kB)
MIN_FREE_BYTES = 256 * 1024  # a streaming recording stops below this much free disk

HEADER_LEN = 4096  # bytes of the .npy header: room for the shape to grow, page-aligned data


def npy_header(rows: int) -> bytes:
    """A .npy (version 1.0) header for ``rows`` rows of DTYPE, padded to HEADER_LEN."""
    d = {"descr": np.lib.format.dtype_to_descr(DTYPE), "fortran_order": False, "shape": (rows,)}
    text = repr(d).encode("latin1")
    size = (HEADER_LEN - 10).to_bytes(2, "little")  # after the magic, version and this
    return b"\x93NUMPY\x01\x00" + size + text.ljust(HEADER_LEN - 11) + b"\n"


class ArrayRecorder:
    """Rows written into a .npy file that grows by chunks, through a memory map."""

    def __init__(self, path: Path) -> None:
        self.path = path
        # Made under a temporary name and renamed once it has its header and first chunk:
        # a reader (the live dashboard) never sees an arrays file without a header.
        fresh = path.with_name(NEW_PREFIX + path.name)
        try:
            self.fd = os.open(fresh, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except OSError as e:
            raise StorageError(f"{path}: {e.strerror}") from None
        self.rows = 0
        self.capacity = 0
        self.arr: np.ndarray = np.zeros(0, dtype=DTYPE)
        try:
            self._grow(fresh)
            os.rename(fresh, path)  # the run's own directory: nothing else is there
        except BaseException:
            os.close(self.fd)
            fresh.unlink(missing_ok=True)
            raise

    def _grow(self, path: Path | None = None) -> None:
        """Allocate the next chunk on disk, then map it (OSError when the disk is full)."""
        new = self.capacity + CHUNK_ROWS
        try:
            os.posix_fallocate(self.fd, HEADER_LEN + self.capacity * DTYPE.itemsize,
                               CHUNK_ROWS * DTYPE.itemsize)
        except OSError as e:
            raise StorageError(f"{self.path}: {e.strerror}") from None
        os.pwrite(self.fd, npy_header(new), 0)
        self.arr = np.memmap(path or self.path, dtype=DTYPE, mode="r+", offset=HEADER_LEN,
                             shape=(new,))
        self.capacity = new

    def room(self, n: int) -> np.ndarray:
        """The rows, grown to hold at least ``n``, for a writer that fills them in place
        (hil_bench.lanes.run_one: ``valid`` last, then ``rows`` counts the row)."""
        while self.capacity < n:
            self._grow()
        return self.arr.view(np.ndarray)

    def write(self, row: dict[str, Any]) -> None:
        """One row by column name: every name of COLUMNS but ``valid`` (a KeyError names
        a column nobody filled)."""
        if self.rows == self.capacity:
            self._grow()
        row["valid"] = 1
        self.arr[self.rows] = _ROW(row)
        self.rows += 1

    def close(self) -> None:
        """The file holds exactly the rows written, its header says so."""
        if self.fd < 0:
            return
        del self.arr
        os.pwrite(self.fd, npy_header(self.rows), 0)
        os.ftruncate(self.fd, HEADER_LEN + self.rows * DTYPE.itemsize)
        os.close(self.fd)
        self.fd = -1


class MemoryRecorder:
    """The same rows kept in memory, for runs that write no files."""

    def __init__(self, rows: int) -> None:
        self.arr = np.zeros(rows, dtype=DTYPE)
        self.rows = 0

    def room(self, n: int) -> np.ndarray:
        """All the rows (as many as the run has samples), as ArrayRecorder.room."""
        return self.arr

    def write(self, row: dict[str, Any]) -> None:
        row["valid"] = 1
        self.arr[self.rows] = _ROW(row)
        self.rows += 1

    def close(self) -> None:
        pass


class Recording:
    """A run's recorders: the arrays, and the rerun recording if asked for. ``stream``
    hands rows to rerun as the run goes (HIL runs: a viewer may watch); otherwise rerun
    gets them all in one batch at the end (SIL runs: the arrays were on disk as it went)."""

    def __init__(self, arrays: ArrayRecorder | MemoryRecorder, rerun: Any = None,
                 stream: bool = True) -> None:
        self.arrays, self.rerun, self.stream = arrays, rerun, stream
        self._closed: np.ndarray | None = None
        self.error: StorageError | None = None  # the rerun recording could not be finished

    @property
    def rows(self) -> int:
        return self.arrays.rows

    def write(self, row: dict[str, Any]) -> None:
        a = self.arrays
        a.write(row)
        if self.stream and self.rerun is not None and a.rows % FLUSH_EVERY == 0:
            self._check_space()
            self.rerun.flush(a.arr, a.rows)

    def _check_space(self) -> None:
        """The rerun SDK writes in a thread of its own and says nothing when the disk is
        full: stop the run while there is room left for its last batch and the summary."""
        st = os.fstatvfs(self.arrays.fd)  # type: ignore[union-attr]
        if st.f_bavail * st.f_frsize < MIN_FREE_BYTES:
            raise StorageError(f"{self.rerun.path}: less than {MIN_FREE_BYTES // 1024} KiB "
                               "left on the device")

    def close(self) -> np.ndarray:
        """Flush and close everything (once); returns a copy of the recorded rows."""
        if self._closed is not None:
            return self._closed
        a = self.arrays
        arr = self._closed = np.array(a.arr[: a.rows])
        try:
            if self.rerun is not None:
                try:
                    self.rerun.flush(arr, len(arr), final=True)
                finally:
                    self.rerun.close()
        except StorageError as e:  # the arrays are complete: say so, and go on
            self.error = e
        finally:
            a.close()
        return arr


def columns_markdown() -> str:
    """The table of COLUMNS as docs/bench.md shows it."""
    lines = ["| column | type | meaning |", "|---|---|---|"]
    lines += [f"| `{n}` | {t} | {m} |" for n, t, m in COLUMNS]
    return "\n".join(lines) + "\n"


def load_arrays(path: Path | str) -> np.ndarray:
    """The valid rows of a recording (a run directory or its arrays.npy). A file cut short
    gives the whole rows it holds, with a warning (see open_arrays)."""
    p = Path(path)
    if p.is_dir():
        p = p / ARRAYS_FILE
    arr, counted = open_arrays(p, mmap=False)
    if len(arr) < counted:
        warnings.warn(cut_line(p, len(arr), counted), stacklevel=2)
    return arr[arr["valid"] == 1]


def open_arrays(path: Path, mmap: bool = True) -> tuple[np.ndarray, int]:
    """Every row an arrays file holds (valid or not; read-only memory map or a copy), and
    the rows its header counts. A live run's file is never shorter than its header says
    (a chunk's disk space comes before the header counts it); a file that is (cut by a copy
    or a truncate) still holds whole rows up to the cut, and those are returned, since no
    recorded row should be lost. A file that is empty, whose header is cut or is not a
    recording's is a RunError naming it."""
    try:
        with path.open("rb") as fh:
            shape, dtype = _npy_header(fh)
            offset, size = fh.tell(), os.fstat(fh.fileno()).st_size
    except FileNotFoundError:
        raise RunError(f"{path}: no such file") from None
    except OSError as e:
        raise RunError(f"{path}: cannot read it: {e.strerror}") from None
    except ValueError as e:
        raise RunError(f"{path}: not a readable recording ({e})") from None
    if len(shape) != 1 or dtype.names is None or "valid" not in dtype.names:
        raise RunError(f"{path}: not a recording's arrays (shape {shape}, dtype {dtype})")
    rows = min(shape[0], max(size - offset, 0) // dtype.itemsize)
    if rows == 0:
        return np.zeros(0, dtype=dtype), shape[0]
    if mmap:
        return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=(rows,)), shape[0]
    with path.open("rb") as fh:
        fh.seek(offset)
        return np.fromfile(fh, dtype=dtype, count=rows), shape[0]


def cut_line(path: Path, held: int, counted: int) -> str:
    return (f"{path}: cut short: it holds {held} of the {counted} rows its header counts "
            "(those are read)")


def _npy_header(fh: Any) -> tuple[tuple[int, ...], np.dtype]:
    """The shape and dtype of a .npy file's header (ValueError when it is not one)."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    else:
        raise ValueError(f".npy version {version}")
    if fortran:
        raise ValueError("Fortran order")
    return shape, dtype


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write atomically (temp file + rename), so a reader never sees half a file."""
    create_parents(path)
    write_text(path, json.dumps(_clean(data), indent=2) + "\n")


def _clean(v: Any) -> Any:
    """JSON has no NaN: write null instead; numpy scalars become Python numbers."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
