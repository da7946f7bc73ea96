"""hil-bench's pytest plugin: test your own firmware against the bench (docs/testing.md).

Loaded in every project that has hil-bench installed (the ``pytest11`` entry point). It adds
the options ``--hil-target sil|vmcu|PORT`` (default vmcu, lockstep), ``--hil-elf PATH`` (the
firmware under test instead of ours), ``--hil-baud B`` and ``--hil-port PORT`` (enables the
tests marked ``hardware``), the fixtures ``hil_run``, ``hil_vmcu`` and ``hil_firmware``, the
marker ``hil_scenario(name, **overrides)``, and a report section with the summary and the
run directory of every run a failing test made.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from hil_bench.link.protocol import DEFAULT_BAUD

_RUNS_KEY = pytest.StashKey[list]()


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("hil-bench", "hil-bench: test firmware against the bench")
    g.addoption("--hil-target", default="vmcu",
                help="sil, vmcu (the virtual MCU, lockstep; default) or a serial port")
    g.addoption("--hil-elf", default=None, type=Path,
                help="the firmware under test (speaking docs/protocol.md) instead of ours")
    g.addoption("--hil-baud", default=DEFAULT_BAUD, type=int, help="link speed")
    g.addoption("--hil-port", default=None,
                help="a board's serial port: runs the tests marked hardware")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "hil_scenario(name, **overrides): the scenario (and "
                            "hil_bench.run keywords) hil_run() runs; several parametrise")
    config.addinivalue_line("markers", "hardware: needs a real board: give its port with "
                            "--hil-port (skipped otherwise)")
    check_options(config)


def check_options(config: pytest.Config) -> None:
    """Bad hil-bench options stop the session with one usage error, before any test runs
    (not one ERROR per test). The checks are the runs' own (check_target)."""
    from hil_bench.errors import UserError
    from hil_bench.firmware import foreign_elf
    from hil_bench.runner.targets import check_target

    o = config.option
    target = o.hil_port or o.hil_target
    option = "--hil-port" if o.hil_port else "--hil-target"
    try:
        check_target(target, None, DEFAULT_BAUD, None)
    except UserError as e:
        raise pytest.UsageError(
            f"{option} {target}: {e} (give sil, vmcu or a serial port)") from None
    try:
        if o.hil_elf is not None:
            foreign_elf(o.hil_elf, "--hil-elf")  # exists, readable, an ELF file
        check_target(target, None, o.hil_baud, None, o.hil_elf)
    except UserError as e:  # the runs' messages name their own options (--baud, --hil-elf)
        raise pytest.UsageError(str(e).replace("--baud ", "--hil-baud ", 1)) from None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hil-port"):
        return
    skip = pytest.mark.skip(reason="needs a real board: give its port with --hil-port")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """Several hil_scenario markers on one test: one test per marker."""
    marks = list(metafunc.definition.iter_markers("hil_scenario"))
    if len(marks) > 1 and "hil_run" in metafunc.fixturenames:
        metafunc.parametrize("hil_scenario_mark", marks, indirect=True,
                             ids=[str(m.args[0]) if m.args else "default" for m in marks])


@pytest.fixture
def hil_scenario_mark(request: pytest.FixtureRequest) -> Any:
    """The hil_scenario marker this test runs (parametrised, or the only one, or None)."""
    if hasattr(request, "param"):
        return request.param
    return request.node.get_closest_marker("hil_scenario")


@pytest.fixture
def hil_firmware(request: pytest.FixtureRequest) -> Path | None:
    """The ELF under test: --hil-elf, or None for ours (built for each scenario it runs)."""
    elf = request.config.getoption("--hil-elf")
    return None if elf is None else Path(elf).resolve()


@pytest.fixture
def hil_run(request: pytest.FixtureRequest, tmp_path: Path, hil_firmware: Path | None,
            hil_scenario_mark: Any) -> Callable[..., Any]:
    """``hil_run(scenario=None, **overrides) -> hil_bench.Result``: one run on the chosen
    target (--hil-target; vmcu in lockstep unless pacing= says otherwise), into a run
    directory of its own under the test's tmp_path. Without a scenario it runs the test's
    hil_scenario marker."""
    from hil_bench.api import run

    opts = request.config.option
    target = opts.hil_port or opts.hil_target
    runs: list[Any] = request.node.stash.setdefault(_RUNS_KEY, [])

    def go(scenario: str | None = None, **overrides: Any) -> Any:
        kw: dict[str, Any] = {}
        if scenario is None and hil_scenario_mark is not None:
            scenario = hil_scenario_mark.args[0] if hil_scenario_mark.args else None
            kw.update(hil_scenario_mark.kwargs)
        kw.update(overrides)
        if target != "sil":
            kw.setdefault("pacing", "lockstep")
            kw.setdefault("elf", hil_firmware)
        kw.setdefault("baud", opts.hil_baud)
        out = tmp_path / f"run{len(runs) + 1}"
        res = run(scenario or "paper-delay2", target=target, out=out, rerun=False, **kw)
        runs.append(res)
        return res

    return go


class ExpectLink:
    """The virtual MCU's link for a test: send messages, expect answers."""

    def __init__(self, link: Any) -> None:
        self._link = link

    def send(self, msg: Any) -> int:
        return self._link.send(msg)

    def expect(self, kind: Any, timeout: float = 10.0, **fields: Any) -> Any:
        """The next message of ``kind`` (a MsgType or a message class) whose ``fields``
        have the given values (floats compared to 1e-6); fails the test naming what came
        instead. It returns as soon as the message comes: the timeout is for a firmware that
        never answers, generous for a loaded CI machine."""
        __tracebackhide__ = True  # a failure shows the test's line, not the plugin's frame
        from hil_bench.link.protocol import MESSAGE_CLASSES

        cls = kind if isinstance(kind, type) else next(
            c for c in MESSAGE_CLASSES if kind == c.TYPE)
        seen: list[Any] = []
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            frame = self._link.recv(left)
            if frame is None:
                break
            if isinstance(frame.msg, cls) and all(_same(getattr(frame.msg, k), v)
                                                  for k, v in fields.items()):
                return frame.msg
            seen.append(frame.msg)
        want = f"{cls.__name__}({', '.join(f'{k}={v!r}' for k, v in fields.items())})"
        pytest.fail(f"expected {want} within {timeout:g} s; got {seen or 'nothing'}")


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-6)
    return bool(a == b)


class HilVmcu:
    """A started virtual MCU: ``port``, ``reset()``, ``link`` (send / expect)."""

    def __init__(self, mcu: Any, link: ExpectLink) -> None:
        self.mcu, self.link = mcu, link

    @property
    def port(self) -> str:
        return str(self.mcu.port)

    def reset(self) -> None:
        self.mcu.reset()


@pytest.fixture
def hil_vmcu(request: pytest.FixtureRequest, hil_firmware: Path | None) -> Iterator[HilVmcu]:
    """The firmware under test (or ours for paper-delay2) in a virtual MCU of this test's
    own, lockstep, its port opened."""
    from hil_bench.config import load_run
    from hil_bench.link import Link, open_transport
    from hil_bench.runner.targets import firmware_for
    from hil_bench.vmcu import VirtualMCU

    baud = request.config.getoption("--hil-baud")
    elf = hil_firmware or firmware_for(load_run("paper-delay2"), baud)
    with VirtualMCU(elf, pacing="lockstep", baud=baud) as mcu:  # its UART at --hil-baud
        transport = open_transport(mcu.port, baud)
        try:
            yield HilVmcu(mcu, ExpectLink(Link(transport)))
        finally:
            transport.close()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    """A failing test that made runs gets a section with each run's figures and directory."""
    report = yield
    runs = item.stash.get(_RUNS_KEY, [])
    if report.when == "call" and report.failed and runs:
        from hil_bench.api import describe

        report.sections.append(("hil-bench runs", "\n".join(describe(r) for r in runs)))
    return report
