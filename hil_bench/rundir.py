"""Run directories and output paths: a run owns its directory, and every file of it appears
whole.

A run directory is created exclusively (``os.mkdir`` fails if it exists), so two runs can
never share one, even when started in the same second: the default name gets a suffix
until the creation succeeds. An existing directory given as the output is refused, unless it
is a finished hil-bench run directory and ``force`` is given; then its run files are
replaced and nothing else in it is touched. Files written whole (JSON, TOML) go to a
temporary name and are renamed into place.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hil_bench.errors import StorageError, UserError

RUNS_DIR = Path("runs")
SUMMARY_FILE = "summary.json"
# Every file a run writes; --force replaces these and only these.
RESERVE_FILE = ".hil-bench-reserve"
NEW_PREFIX = ".new-"  # the arrays file's name until it has its header (records.ArrayRecorder)
RESERVE_BYTES = 64 * 1024  # kept free for the summary of a run that filled the disk
# hil-bench export's default files in a run directory (hil_bench/export.py): derived from
# the run, so they are its files too (a --force run replaces them with the rest).
EXPORT_FILES = {"parquet": "arrays.parquet", "csv": "arrays.csv"}
CSV_METADATA_SUFFIX = "-metadata.json"  # a CSV's units beside it: arrays.csv-metadata.json
RUN_FILES = ("arrays.npy", "recording.rrd", SUMMARY_FILE, "firmware.json", "scenario.toml",
             "vehicle.toml", "controller.toml", RESERVE_FILE, "recording.rrd.part",
             f"{NEW_PREFIX}arrays.npy", *EXPORT_FILES.values(),
             EXPORT_FILES["csv"] + CSV_METADATA_SUFFIX)


@dataclass(frozen=True)
class Claimed:
    """A directory already created for one run (by default_run_dir or claim_run_dir)."""

    path: Path


NAME_BYTES = 64  # of a scenario's name in a default run directory's name (a file name's
# limit is 255 bytes, and the name's own limit is its file's)


def default_run_dir(name: str, target: str, base: Path = RUNS_DIR) -> Path:
    """A new directory ``base/<time>-<name>-<target>`` (``-2``, ``-3``... when taken)."""
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    name = name_part(name)
    _mkdir_parents(base, "--out")
    for n in range(1, 10_000):
        path = base / f"{stamp}-{name}-{target}{'' if n == 1 else f'-{n}'}"
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
        except OSError as e:
            raise UserError(f"cannot create the run directory {path}: {e.strerror}") from None
    raise UserError(f"{base}: no free run directory name for {stamp}-{name}-{target}")


def name_part(name: str) -> str:
    """``name`` as a part of a directory name: a slash (a ``name`` key may hold one) is
    ``_``, and a name longer than NAME_BYTES is cut, with 8 hex digits of its hash so that
    two long names that differ only at their end still give different directories."""
    name = name.replace("/", "_").replace("\0", "_")
    raw = name.encode()
    if len(raw) <= NAME_BYTES:
        return name
    digest = hashlib.sha256(raw).hexdigest()[:8]
    head = raw[: NAME_BYTES - 9].decode(errors="ignore")  # whole characters only
    return f"{head}~{digest}"


def claim_run_dir(out: Path, force: bool = False) -> Path:
    """Create ``out`` for a run, or with ``force`` take over a finished run's directory."""
    return claim_dir(out, force, is_finished_run, RUN_FILES)


def claim_dir(out: Path, force: bool, finished: Callable[[Path], bool],
              contents: tuple[str, ...]) -> Path:
    """Create ``out``; or, with ``force`` and when ``finished(out)``, remove ``contents``
    (files or directories hil-bench wrote there) and take it over."""
    _mkdir_parents(out.parent, "--out")
    try:
        out.mkdir()
        return out
    except FileExistsError:
        pass
    except OSError as e:
        raise UserError(f"--out {out}: cannot create it: {e.strerror}") from None
    if not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    if not force:
        raise UserError(f"--out {out}: exists; give a new directory (or --force to replace "
                        "a finished run there)")
    if not finished(out):
        raise UserError(f"--out {out}: --force replaces only what a finished hil-bench run "
                        "wrote, and this directory holds something else (or no summary)")
    for name in contents:
        target = out / name
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        else:
            target.unlink(missing_ok=True)
    _check_writable(out, "--out")
    return out


def is_finished_run(path: Path) -> bool:
    """A directory hil-bench wrote a run into, with its summary: nothing of the user's."""
    try:
        s = json.loads((path / SUMMARY_FILE).read_text())
    except (OSError, ValueError):
        return False
    extra = {p.name for p in path.iterdir()} - set(RUN_FILES)
    return isinstance(s, dict) and {"scenario", "target", "steps"} <= s.keys() and not extra


def check_out_dir(path: Path, option: str) -> None:
    """A directory a command writes its own files into (created if missing)."""
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {path}: is a file, not a directory")
    _mkdir_parents(path, option)
    _check_writable(path, option)


def check_out_file(path: Path, option: str) -> None:
    """A file the command will write at the end: not a directory, and its directory either
    takes files or can be made in the nearest directory that exists (checked before any
    work, creating nothing: a command that then fails leaves no directory behind;
    ``create_parents`` makes them when the file is written)."""
    if path.is_dir():
        raise UserError(f"{option} {path}: is a directory; give a file name")
    _check_writable(_existing_ancestor(path.parent, option), option)


def create_parents(path: Path) -> None:
    """The directories above a file about to be written (those check_out_file checked)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise StorageError(f"{path.parent}: cannot create it: {e.strerror}") from None


def _existing_ancestor(directory: Path, option: str) -> Path:
    """``directory`` or the nearest of its parents that exists; a file on the way is an
    error naming the option."""
    for candidate in (directory, *directory.parents):
        if candidate.is_dir():
            return candidate
        if candidate.exists() or candidate.is_symlink():
            raise UserError(f"{option} {directory}: a part of the path is a file")
    return Path(".")  # a relative path whose first part does not exist


def discard_run_files(path: Path) -> None:
    """Take back a run directory whose run never started: its run files, then the directory
    if nothing else is in it."""
    for name in RUN_FILES:
        (path / name).unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        path.rmdir()


def reserve_space(run_dir: Path) -> Path:
    """Set RESERVE_BYTES of the disk aside in the run directory; the run deletes the file
    before it writes its summary, so even a run that filled the disk can write one."""
    path = run_dir / RESERVE_FILE
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.posix_fallocate(fd, 0, RESERVE_BYTES)
    except OSError as e:
        raise StorageError(f"{run_dir}: no room for a run: {e.strerror}") from None
    finally:
        os.close(fd)
    return path


def write_text(path: Path, text: str) -> None:
    """Write atomically (temp file + rename), so a reader never sees half a file."""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise StorageError(f"{path}: {e.strerror}") from None
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise StorageError(f"{path}: {e.strerror}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _mkdir_parents(path: Path, option: str) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UserError(f"{option} {path}: a part of the path is a file") from None
    except NotADirectoryError:
        raise UserError(f"{option} {path}: a part of the path is a file") from None
    except OSError as e:
        raise UserError(f"{option} {path}: cannot create it: {e.strerror}") from None


def _check_writable(directory: Path, option: str) -> None:
    try:
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=".hil-bench-write-test.")
    except OSError as e:
        raise UserError(f"{option} {directory}: cannot write there: {e.strerror}") from None
    os.close(fd)
    os.unlink(tmp)
