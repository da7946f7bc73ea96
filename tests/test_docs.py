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
