"""What the recorder tells the graph about its bag, on ``/diagnostics`` (pure: no rclpy).

The recorder publishes a :class:`RecorderStatus` whenever it matched a
publisher or lost one, and after every flush. It is how the rest of the graph
knows, without reading the bag, that the recorder hears every publisher before
the first cycle (:meth:`RecorderStatus.unmatched`, against the publishers the
ROS graph lists) and that it made every message safe in its files
(:attr:`RecorderStatus.recorded`).
"""

from __future__ import annotations

from dataclasses import dataclass

DIAGNOSTIC_NAME = "h2df_bringup: recorder"
"""``name`` of the recorder's status on /diagnostics."""
MATCHED = "publishers matched "
RECORDED = "messages recorded "
"""Key prefixes of the status's values, each followed by a topic name."""


@dataclass(frozen=True)
class RecorderStatus:
    """Per recorded topic: the publishers the recorder's subscription matched, and the messages in its bag."""

    matched: dict[str, int]
    """Topic (its resolved name, as the bag holds it) -> publishers its subscription is matched with now."""
    recorded: dict[str, int]
    """Topic -> messages made safe in the bag's files (written and flushed)."""

    def values(self) -> dict[str, int]:
        """The status as the flat key-value pairs of a diagnostic status."""
        return {**{MATCHED + topic: count for topic, count in self.matched.items()},
                **{RECORDED + topic: count for topic, count in self.recorded.items()}}

    @classmethod
    def from_values(cls, values: dict[str, str]) -> RecorderStatus:
        """The status from a diagnostic status's key-value pairs (:meth:`values`, as text)."""
        def by_topic(prefix: str) -> dict[str, int]:
            return {key.removeprefix(prefix): int(value) for key, value in values.items() if key.startswith(prefix)}
        return cls(by_topic(MATCHED), by_topic(RECORDED))

    def unmatched(self, publishers: dict[str, int]) -> dict[str, tuple[int, int]]:
        """Recorded topics with more ``publishers`` (topic -> publishers in the graph) than the recorder matched:
        topic -> (matched, in the graph); empty when it hears every one of them."""
        return {topic: (self.matched[topic], publishers.get(topic, 0)) for topic in self.matched
                if self.matched[topic] < publishers.get(topic, 0)}


def describe_unmatched(unmatched: dict[str, tuple[int, int]] | None) -> str:
    """What :meth:`RecorderStatus.unmatched` found, in words (``None``: no status came)."""
    if unmatched is None:
        return "no recorder status yet"
    return "; ".join(f"{topic}: the recorder hears {matched} of {listed} publishers"
                     for topic, (matched, listed) in unmatched.items())
