"""Runs: the one step loop, its controller endpoints and pacers, and the run summary."""
