"""The docs say what the code does: generated tables match, nothing cites outside files."""

import subprocess

from hil_bench.records import columns_markdown


def test_the_column_table_in_docs_bench_md_is_records_columns(root):
    table = columns_markdown()
    assert table in (root / "docs" / "bench.md").read_text(), (
        f"docs/bench.md's column table differs from hil_bench.records.COLUMNS; it is:\n{table}")


def test_no_file_of_the_project_cites_a_file_outside_the_repository(root):
    files = subprocess.run(["git", "ls-files"], cwd=root, capture_output=True, text=True,
                           check=True).stdout.split()
    design, shared = "DESIGN" + ".md", "../" + "shared/"  # apart: this file cites neither
    cited = [f for f in files if (root / f).is_file() and not f.endswith(".png")
             and (design in (text := (root / f).read_text(errors="replace"))
                  or shared in text)]
    assert cited == []


def test_docs_api_md_names_what_every_command_wraps_and_each_name_exists(root):
    """docs/api.md's table of what each command calls: a row for every subcommand of the
    CLI, and every hil_bench.* name in it is a real module, class or function."""
    import importlib
    import re

    from hil_bench.cli import build_parser

    text = (root / "docs" / "api.md").read_text()
    table = text.split("## What each command calls", 1)[1].split("\n## ", 1)[0]
    rows = [r for r in table.splitlines() if r.startswith("| `")]
    documented = {c for r in rows for c in re.findall(r"`([a-z-]+)`", r.split("|")[1])}
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert documented == set(sub.choices), "docs/api.md: the commands differ from the CLI's"
    names = set(re.findall(r"`(hil_bench(?:\.\w+)+)`", table))
    assert len(names) >= 10
    for name in sorted(names):
        module, _, attr = name.rpartition(".")
        try:
            importlib.import_module(name)
        except ModuleNotFoundError:
            assert hasattr(importlib.import_module(module), attr), f"docs/api.md: {name}"
