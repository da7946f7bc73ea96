"""Sweeps: a grid of configurations x seeds, run as points on a Dask cluster (a local one
by default), results appended to a Parquet file as the points finish (docs/sweeps.md)."""
