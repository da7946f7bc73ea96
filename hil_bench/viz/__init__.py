"""Live and recorded plots: rerun recordings and the pyqtgraph dashboard."""
