"""A small typed publish/subscribe bus for the rover's messages (as PX4's uORB topics).

A :class:`Topic` names a message type; the daemon publishes each message once and never knows
who listens: the flight recorder, the live view (through the recorder), the operator telemetry
and the simulator's truth scoring are all subscribers. Delivery is synchronous, in subscription
order, on the publisher's thread (the event loop): a subscriber must be quick and must not
block. A subscriber that raises is logged and counted; the others still get the message.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import structlog

log = structlog.get_logger(__name__)

M = TypeVar("M")


@dataclass(frozen=True, eq=False)
class Topic(Generic[M]):
    """A named channel carrying messages of one type."""

    name: str
    type: type


class Bus:
    """Subscribers per topic; :meth:`publish` calls each one with the message."""

    def __init__(self) -> None:
        self._subscribers: dict[Topic[Any], list[Callable[[Any], None]]] = defaultdict(list)
        self.published: dict[str, int] = defaultdict(int)
        self.subscriber_errors = 0

    def subscribe(self, topic: Topic[M], callback: Callable[[M], None]) -> None:
        self._subscribers[topic].append(callback)

    def has_subscribers(self, topic: Topic[Any]) -> bool:
        return bool(self._subscribers.get(topic))

    def publish(self, topic: Topic[M], message: M) -> None:
        if not isinstance(message, topic.type):
            raise TypeError(f"{topic.name} carries {topic.type.__name__}, got {type(message).__name__}")
        self.published[topic.name] += 1
        for callback in self._subscribers.get(topic, ()):
            try:
                callback(message)
            except Exception as err:  # a listener's defect must not stop the rover's loop
                self.subscriber_errors += 1
                log.error("bus_subscriber_failed", topic=topic.name, error=f"{type(err).__name__}: {err}")
