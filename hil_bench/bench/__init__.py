"""HIL runs: the plant against the firmware over a serial link."""
