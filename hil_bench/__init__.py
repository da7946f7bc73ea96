"""hil-bench: hardware-in-the-loop bench for TWPTR firmware."""
__version__ = "0.1.0"
