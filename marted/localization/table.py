"""Wall indices and the candidate table layout shared by the matching kernels (thesis 3.2).

A candidate transform is the sensor pose in the arena frame; the kernels pass candidates as
rows of one float table (numba-friendly), with the columns named here.
"""

from __future__ import annotations

import math

import numpy as np

from marted.geometry import wrap_pi
from marted.localization._jit import njit

# Walls by index, with the direction of their outward normal seen from inside the arena.
START, FAR, RIGHT, LEFT = 0, 1, 2, 3
WALL_NORMAL_RAD = np.array([math.pi, 0.0, -math.pi / 2, math.pi / 2])
WALL_INDEX = {"start": START, "far": FAR, "right": RIGHT, "left": LEFT}

# Candidate table columns: pose, range-weighted inlier score, inlier counts (all, on x walls,
# on y walls), the 3x3 covariance row-major, and the longest stretch of one x / one y wall seen.
C_YAW, C_TX, C_TY, C_SCORE, C_INLIERS, C_XIN, C_YIN, C_COV = 0, 1, 2, 3, 4, 5, 6, 7
C_XSPAN, C_YSPAN = C_COV + 9, C_COV + 10
C_COLUMNS = C_COV + 11

# Two transforms closer than this are one candidate.
SAME_POSE_M = 0.05
SAME_POSE_RAD = math.radians(3.0)

wrap = njit(wrap_pi)
