"""Writing a resolved run configuration back as TOML, so a run directory can be re-run:
``hil-bench sim --scenario RUN_DIR/scenario.toml`` finds the vehicle.toml and
controller.toml written beside it."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from hil_bench.config import RunConfig
from hil_bench.rundir import write_text


def _scalar(v: Any) -> str:
    if isinstance(v, list | tuple):  # an array of scalars
        return "[" + ", ".join(_scalar(e) for e in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    s = str(v).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{s}"'


def _is_tables(v: Any) -> bool:
    return isinstance(v, list | tuple) and bool(v) and all(isinstance(e, dict) for e in v)


def _inline(table: dict[str, Any]) -> str:
    items = ", ".join(f"{k} = {_scalar(v)}" for k, v in table.items() if v is not None)
    return "{ " + items + " }"


def dumps(data: dict[str, Any], prefix: str = "") -> str:
    """TOML for nested dicts of scalars and arrays of tables (``[[events]]``, their own
    tables inline), tables after the plain keys as TOML requires; None values are left out
    (a key that is absent)."""
    lines = [f"{k} = {_scalar(v)}" for k, v in data.items()
             if v is not None and not isinstance(v, dict) and not _is_tables(v)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{prefix}{k}]")
            lines.append(dumps(v, f"{prefix}{k}.").lstrip("\n"))
    for k, v in data.items():
        for element in v if _is_tables(v) else ():
            lines.append(f"\n[[{prefix}{k}]]")
            lines += [f"{ek} = {_inline(ev) if isinstance(ev, dict) else _scalar(ev)}"
                      for ek, ev in element.items() if ev is not None]
    return "\n".join(line for line in lines if line != "")


def write_resolved(run: RunConfig, path: Path) -> None:
    """scenario.toml (named as the run, with its [faults]) and the two files it names."""
    sc = dataclasses.asdict(run.scenario)
    sc.update(name=run.name, vehicle="vehicle.toml", controller_settings="controller.toml")
    if run.faults is not None:
        sc["faults"] = run.faults.as_table()
    header = f"# resolved from {run.source} with command-line overrides applied\n"
    write_text(path, header + dumps(sc) + "\n")
    write_text(path.parent / "vehicle.toml", dumps(dataclasses.asdict(run.vehicle)) + "\n")
    write_text(path.parent / "controller.toml", dumps(dataclasses.asdict(run.controller)) + "\n")
