"""Static figures as PNG with pyqtgraph's exporter (headless: Qt's offscreen platform)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b"]


@dataclass
class Series:
    label: str
    t: np.ndarray
    y: np.ndarray


def _app():  # type: ignore[no-untyped-def]
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    import pyqtgraph as pg

    pg.setConfigOptions(antialias=True, background="w", foreground="k")
    return pg, pg.mkQApp()


def _export(app, win, path: Path, width: int) -> Path:  # type: ignore[no-untyped-def]
    """Lay ``win`` out (offscreen too), write it to ``path`` as a PNG ``width`` wide."""
    from pyqtgraph.exporters import ImageExporter

    win.show()
    app.processEvents()
    path.parent.mkdir(parents=True, exist_ok=True)
    exporter = ImageExporter(win.scene())
    exporter.parameters()["width"] = width
    exporter.export(str(path))
    win.close()
    return path


def export_panels(
    path: Path, title: str, panels: list[tuple[str, list[Series]]], width: int = 1000
) -> Path:
    """One PNG: ``panels`` stacked vertically, each (y-axis label, series), time on x."""
    pg, app = _app()
    win = pg.GraphicsLayoutWidget()
    win.resize(width, 260 * len(panels) + 40)
    win.addLabel(title, row=0, col=0)
    first = None
    for i, (ylabel, series) in enumerate(panels):
        plot = win.addPlot(row=i + 1, col=0)
        plot.showGrid(x=True, y=True, alpha=0.3)
        plot.setLabel("left", ylabel)
        plot.getAxis("left").enableAutoSIPrefix(False)  # units as labelled, no "x0.001"
        plot.setLabel("bottom", "time [s]")
        plot.addLegend(offset=(10, 10))
        for j, s in enumerate(series):
            plot.plot(s.t, s.y, pen=pg.mkPen(COLORS[j % len(COLORS)], width=2), name=s.label)
        if first is None:
            first = plot
        else:
            plot.setXLink(first)
    return _export(app, win, path, width)


def export_heatmaps(path: Path, title: str, maps: list[tuple[str, np.ndarray]],
                    x: list[str], y: list[str], xlabel: str, ylabel: str,
                    levels: tuple[float, float], width: int = 1200) -> Path:
    """One PNG: ``maps`` side by side, each (title, values[len(y), len(x)]) on a common
    colour scale ``levels``, every cell labelled with its value (NaN: blank)."""
    pg, app = _app()
    win = pg.GraphicsLayoutWidget()
    win.resize(width, 420)
    win.addLabel(title, row=0, col=0, colspan=len(maps))
    cmap = pg.colormap.get("viridis")
    for i, (name, values) in enumerate(maps):
        plot = win.addPlot(row=1, col=i, title=name)
        img = pg.ImageItem(np.nan_to_num(values.T, nan=levels[0]))
        img.setLookupTable(cmap.getLookupTable(nPts=256))
        img.setLevels(levels)
        plot.addItem(img)
        plot.getAxis("bottom").setTicks([[(j + 0.5, s) for j, s in enumerate(x)]])
        plot.getAxis("left").setTicks([[(j + 0.5, s) for j, s in enumerate(y)]])
        plot.setLabel("bottom", xlabel)
        plot.setLabel("left", ylabel)
        for (r, c), v in np.ndenumerate(values):
            if np.isfinite(v):
                dark = v < levels[0] + 0.6 * (levels[1] - levels[0])  # viridis: dark below
                label = pg.TextItem(f"{v:.2g}", color="w" if dark else "k", anchor=(0.5, 0.5))
                label.setPos(c + 0.5, r + 0.5)
                plot.addItem(label)
    return _export(app, win, path, width)
