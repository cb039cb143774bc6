"""Hardware drivers (shipped as marted.drivers)."""
