"""Landmark localization from one LIDAR scan and pose tracking between fixes (thesis chapter 3)."""

from marted.localization.matching import Localizer
from marted.localization.result import Candidate, Fix, PosePrior
from marted.localization.tracker import FixDecision, PoseTracker, TrackState

__all__ = ["Candidate", "Fix", "FixDecision", "Localizer", "PosePrior", "PoseTracker", "TrackState"]
