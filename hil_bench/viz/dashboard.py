"""A live pyqtgraph dashboard of a run: the panels of the rerun blueprint at ~30 fps.

It runs in a process of its own and reads the run's arrays.npy, which the bench writes into
a shared memory map as it goes (the file grows by chunks: the map is opened again when it
has grown): nothing of the plotting reaches the bench loop (a busy Python thread in the
loop's process would cost it milliseconds of lateness).

    python -m hil_bench.viz.dashboard RUN_DIR            # watch a run (or view a finished one)
    python -m hil_bench.viz.dashboard RUN_DIR --png F    # render once to a PNG (headless)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from hil_bench.errors import UserError
from hil_bench.records import ARRAYS_FILE, cut_line, open_arrays
from hil_bench.rundir import create_parents
from hil_bench.viz.rerun_log import PANELS, SERIES

WINDOW_S = 10.0  # seconds of history shown
COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e"]


def _wait_for(path: Path, wait_s: float) -> Path:
    deadline = time.monotonic() + wait_s
    while not path.exists():
        if time.monotonic() > deadline:
            raise SystemExit(f"hil-bench dashboard: error: {path} does not exist")
        time.sleep(0.1)
    return path


class Dashboard:
    def __init__(self, path: Path, title: str) -> None:
        import pyqtgraph as pg

        pg.setConfigOptions(antialias=False, background="w", foreground="k")
        self.path = path
        self._size = -1
        self._said_cut = False
        self.arr = self._reload()
        self.win = pg.GraphicsLayoutWidget(title=title)
        self.win.resize(1400, 900)
        self.curves: list[tuple[object, str, float]] = []
        first = None
        for i, panel in enumerate(PANELS):
            plot = self.win.addPlot(row=i // 2, col=i % 2, title=panel.replace("_", " "))
            plot.showGrid(x=True, y=True, alpha=0.3)
            plot.addLegend(offset=(5, 5))
            plot.getAxis("left").enableAutoSIPrefix(False)
            if first is None:
                first = plot
            else:
                plot.setXLink(first)
            series = [s for s in SERIES if s[0].split("/")[0] == panel]
            for j, (_, col, scale, label) in enumerate(series):
                curve = plot.plot(pen=pg.mkPen(COLORS[j % len(COLORS)], width=1.5), name=label)
                self.curves.append((curve, col, scale))

    def _reload(self) -> np.ndarray:
        """The arrays as the file holds them now (mapped again after it grew)."""
        size = self.path.stat().st_size
        if size != self._size:
            self.arr, counted = open_arrays(self.path)
            if len(self.arr) < counted and not self._said_cut:
                print(f"hil-bench dashboard: {cut_line(self.path, len(self.arr), counted)}",
                      file=sys.stderr)
                self._said_cut = True
            self._size = size
        return self.arr

    def update(self) -> int:
        """Redraw the last WINDOW_S seconds; returns the number of rows shown."""
        valid = np.asarray(self._reload()["valid"])
        n = int(np.count_nonzero(valid))
        if n == 0:
            return 0
        rows = np.asarray(self.arr[:n])
        t = rows["t"]
        sel = t >= t[-1] - WINDOW_S
        for curve, col, scale in self.curves:
            curve.setData(t[sel], rows[col][sel].astype(float) * scale)  # type: ignore[attr-defined]
        return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="hil-bench dashboard", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--png", type=Path, help="render once to this PNG and exit")
    ap.add_argument("--fps", type=float, default=30.0)
    args = ap.parse_args(argv)
    if args.png and not os.environ.get("DISPLAY"):
        os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    import pyqtgraph as pg

    app = pg.mkQApp("hil-bench dashboard")
    dash = Dashboard(_wait_for(args.run_dir / ARRAYS_FILE, 30.0), f"hil-bench: {args.run_dir}")
    dash.win.show()
    if args.png:
        from pyqtgraph.exporters import ImageExporter

        shown = dash.update()
        app.processEvents()
        exporter = ImageExporter(dash.win.scene())
        exporter.parameters()["width"] = 1400
        create_parents(args.png)  # checked by the command before, made only now
        exporter.export(str(args.png))
        print(f"{args.png}: {shown} samples")
        return 0
    timer = pg.QtCore.QTimer()
    timer.timeout.connect(dash.update)
    timer.start(int(1000 / args.fps))
    return int(app.exec())


if __name__ == "__main__":
    try:
        sys.exit(main())
    except UserError as e:  # run --dashboard's process: one line, as the commands give
        sys.exit(f"hil-bench dashboard: error: {e}")
