"""Attitude (thesis section 2.3): the AHRS, the SASS servo angles and the zeroing statistics.

Pure: samples and config sections in, estimates out; no I/O, no clock, no simulator (the
zeroing procedure is :mod:`marted.zeroing`, the calibration file :mod:`marted.io.calibration`).
"""
