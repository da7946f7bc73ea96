"""scripts/fault_table.py writes docs/faults.md by replacing only what lies between its
markers: the prose around them is kept byte for byte, and a page it cannot fill is said in
one line before any work."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from types import ModuleType

import pytest

from hil_bench.errors import UserError
from hil_bench.paths import ROOT

PAGE = """# A page

Prose before, with a table of its own that is not generated:

| a | b |
|---|---|
| 1 | 2 |

<!-- fault_table: kinds -->

| old | table |
|---|---|
| 9 | 9 |

<!-- /fault_table -->

Prose between, hand-written, that cites a marker, `<!-- fault_table: NAME -->`.
<!-- fault_table: findings -->
- an old finding
<!-- /fault_table -->

Prose after.
"""


@pytest.fixture(scope="module")
def fault_table() -> Iterator[ModuleType]:
    spec = importlib.util.spec_from_file_location("fault_table", ROOT / "scripts" /
                                                  "fault_table.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["fault_table"] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    del sys.modules["fault_table"]


def outside(text: str) -> list[str]:
    """The lines outside the markers."""
    keep, inside = [], False
    for line in text.splitlines():
        if line.startswith("<!-- fault_table:"):
            inside = True
        elif line == "<!-- /fault_table -->":
            inside = False
        elif not inside:
            keep.append(line)
    return keep


def test_fill_replaces_the_blocks_and_keeps_the_prose(tmp_path, fault_table):
    doc = tmp_path / "faults.md"
    doc.write_text(PAGE)
    parts = {"kinds": ["| kind | bit |", "|---|---|", "| `gyro_stuck` | 0 |"],
             "findings": ["", "- a new finding", "- another", ""]}
    page = fault_table.fill(doc.read_text(), parts, doc)
    assert outside(page) == outside(PAGE)
    assert "| `gyro_stuck` | 0 |" in page and "- another" in page
    assert "| 9 | 9 |" not in page and "an old finding" not in page
    assert page.count("\n<!-- fault_table:") == 2 and page.count("\n<!-- /fault_table -->") == 2
    assert fault_table.fill(page, parts, doc) == page  # a second run changes nothing


@pytest.mark.parametrize(("edit", "message"), [
    (lambda p: p.replace("<!-- /fault_table -->\n\nProse after", "Prose after"),
     "marker without its '<!-- /fault_table -->'"),
    (lambda p: p.replace("fault_table: findings", "fault_table: findngs"),
     "no markers for findings"),
    (lambda p: p + "<!-- fault_table: kinds -->\n<!-- /fault_table -->\n",
     "the block 'kinds' is marked twice"),
])
def test_a_page_it_cannot_fill_is_one_line_naming_it(tmp_path, fault_table, edit, message):
    doc = tmp_path / "faults.md"
    with pytest.raises(UserError, match=message) as e:
        fault_table.fill(edit(PAGE), {"kinds": ["x"], "findings": ["y"]}, doc)
    assert str(doc) in str(e.value) and "\n" not in str(e.value)


def test_the_page_has_a_pair_of_markers_for_every_block(fault_table):
    """docs/faults.md as committed can be filled: what the script checks before any work."""
    fault_table.check_markers(fault_table.DOC.read_text(), fault_table.BLOCKS,
                              fault_table.DOC)


def test_the_kinds_table_takes_the_vehicles_ratings(fault_table):
    """48 V, 80 A, +-500 deg/s and +-4 g come from config/vehicle.toml, not from literals."""
    import dataclasses

    from hil_bench.config import load_run

    v = load_run("paper-delay2").vehicle
    text = " ".join(fault_table.effects(v).values())
    assert "configured 48 V" in text and "configured: 80 A" in text
    assert "+-500 deg/s, 65.5 LSB" in text and "+-4 g" in text
    other = dataclasses.replace(v, driver=dataclasses.replace(v.driver, v_bat=36.0,
                                                              i_max=60.0))
    text = " ".join(fault_table.effects(other).values())
    assert "configured 36 V" in text and "v_bat/36" in text and "plans with 60 A" in text


def test_the_script_refuses_a_page_without_markers_before_any_work(tmp_path, monkeypatch,
                                                                   fault_table):
    """main() on a copy of the project's page with a marker gone: it stops at once with one
    line, before the sweep (which would create --out) and without touching the page."""
    page = tmp_path / "faults.md"
    page.write_text(fault_table.DOC.read_text().replace("<!-- fault_table: detail -->", ""))
    before = page.read_text()
    monkeypatch.setattr(fault_table, "DOC", page)
    monkeypatch.setattr(sys, "argv", ["fault_table.py", "--out", str(tmp_path / "out")])
    with pytest.raises(SystemExit) as e:
        fault_table.main()
    assert "fault_table: " in str(e.value.code) and "marker without its" in str(e.value.code)
    assert "\n" not in str(e.value.code)
    assert not (tmp_path / "out").exists() and page.read_text() == before
