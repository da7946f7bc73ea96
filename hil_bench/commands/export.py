"""``hil-bench export``: a run directory's recording (arrays.npy) as Parquet or CSV, with
its columns' units and the run's summary in the file's metadata (docs/bench.md, "Exporting a
run")."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from hil_bench.rundir import EXPORT_FILES  # the formats (stdlib only: a fast --help)


def register(sub: Any) -> None:
    p = sub.add_parser("export", help="a run's columns as Parquet or CSV", description=__doc__)
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run directory")
    p.add_argument("--format", default="parquet", choices=tuple(EXPORT_FILES),
                   help="parquet (default) or csv (units in FILE-metadata.json beside it)")
    p.add_argument("--out", type=Path,
                   help="the file to write (default RUN_DIR/arrays.parquet or arrays.csv)")
    p.add_argument("--force", action="store_true", help="--out may exist: replace it")
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    from hil_bench.export import export_run  # after argument parsing: pyarrow is not free

    out = export_run(args.run_dir, args.format, args.out, args.force)
    print(f"written: {out}")
    return 0
