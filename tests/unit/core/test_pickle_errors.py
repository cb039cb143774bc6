"""Errors a worker process may raise survive pickling: rebuilt from their fields, not their message
(a MissionFault that could not be rebuilt once took a whole --jobs campaign down)."""

from __future__ import annotations

import pickle

from marted.config import ConfigError
from marted.faults import MissionFault


def test_mission_fault_round_trips_through_pickle() -> None:
    fault = MissionFault({"lidar": "stale scan", "imu": "no samples"})
    back = pickle.loads(pickle.dumps(fault))
    assert type(back) is MissionFault
    assert back.reasons == {"lidar": "stale scan", "imu": "no samples"}
    assert str(back) == str(fault) == "imu: no samples; lidar: stale scan"


def test_config_error_round_trips_through_pickle() -> None:
    err = ConfigError("x.toml", ["a: unknown key", "b: too big"])
    back = pickle.loads(pickle.dumps(err))
    assert (back.path, back.problems, str(back)) == ("x.toml", ["a: unknown key", "b: too big"], str(err))
