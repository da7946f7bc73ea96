"""Runs: the step loop (of runs with an MCU; SIL in lockstep runs as lanes), its
controller endpoints and pacers, and the run summary."""
