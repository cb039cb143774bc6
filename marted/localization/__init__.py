"""Landmark localization from one LIDAR scan and pose tracking between fixes (thesis chapter 3)."""

from marted.localization.matching import Candidate, Fix, Localizer
from marted.localization.tracker import FixDecision, PoseTracker, TrackState

__all__ = ["Candidate", "Fix", "FixDecision", "Localizer", "PoseTracker", "TrackState"]
