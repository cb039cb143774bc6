"""The typed bus: messages reach every subscriber in order, a wrong type is refused, and a
failing subscriber costs only its own delivery."""

from __future__ import annotations

import pytest

from marted.bus import Bus, Topic
from marted.messages import DriveCommand, Pose2D

DRIVE: Topic[DriveCommand] = Topic("drive", DriveCommand)
POSE: Topic[Pose2D] = Topic("pose", Pose2D)


def test_every_subscriber_gets_each_message_in_order() -> None:
    bus = Bus()
    got: list[tuple[str, float]] = []
    bus.subscribe(DRIVE, lambda c: got.append(("a", c.left_m_s)))
    bus.subscribe(DRIVE, lambda c: got.append(("b", c.left_m_s)))
    bus.subscribe(POSE, lambda p: got.append(("pose", p.x_m)))
    bus.publish(DRIVE, DriveCommand(0.0, 0.1, 0.1))
    bus.publish(DRIVE, DriveCommand(0.05, 0.2, 0.2))
    assert got == [("a", 0.1), ("b", 0.1), ("a", 0.2), ("b", 0.2)]
    assert bus.published == {"drive": 2}
    assert bus.has_subscribers(POSE) and not bus.has_subscribers(Topic("other", Pose2D))


def test_a_message_of_the_wrong_type_is_refused() -> None:
    bus = Bus()
    with pytest.raises(TypeError, match="drive carries DriveCommand, got Pose2D"):
        bus.publish(DRIVE, Pose2D(0.0, 1.0, 1.0, 0.0))  # type: ignore[arg-type]


def test_a_failing_subscriber_does_not_stop_the_others() -> None:
    bus = Bus()
    got: list[float] = []

    def broken(_: DriveCommand) -> None:
        raise RuntimeError("disk full")

    bus.subscribe(DRIVE, broken)
    bus.subscribe(DRIVE, lambda c: got.append(c.t_s))
    bus.publish(DRIVE, DriveCommand(1.5, 0.0, 0.0))
    assert got == [1.5] and bus.subscriber_errors == 1
