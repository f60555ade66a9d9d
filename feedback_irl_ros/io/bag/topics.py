"""Recorded topics: name, type and the offered QoS that ``ros2 bag play`` re-offers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import yaml

__all__ = ["QOS_PRESETS", "RecordedTopic", "TopicInfo", "qos_from_profiles"]

#: QoS presets of :class:`TopicInfo` -> (reliability, durability, default depth).
QOS_PRESETS: dict[str, tuple[str, str, int]] = {
    "latched": ("reliable", "transient_local", 1),
    "reliable_volatile": ("reliable", "volatile", 10),
    "best_effort": ("best_effort", "volatile", 10),
}

#: rmw's RMW_DURATION_INFINITE as rosbag2 writes it.
_INFINITE = {"sec": 9223372036, "nsec": 854775807}


@dataclass(frozen=True)
class TopicInfo:
    """A recorded topic.

    Attributes
    ----------
    name : str
        Fully qualified topic name (``/ns/feedback/preference``).
    msgtype : str
        ROS 2 type, e.g. ``"std_msgs/msg/String"``.
    qos : {"latched", "reliable_volatile", "best_effort"}
        The publisher's offered QoS; ``ros2 bag play`` re-offers it, so a
        latched topic is replayed transient-local.
    depth : int, optional
        History depth (default 1 for latched, else 10).
    """

    name: str
    msgtype: str
    qos: str = "reliable_volatile"
    depth: int | None = None

    def __post_init__(self) -> None:
        if (
            not isinstance(self.name, str)
            or not self.name.startswith("/")
            or self.name.endswith("/")
            or "//" in self.name
            or any(c.isspace() for c in self.name)
        ):
            raise ValueError(
                f"topic name must be fully qualified like '/ns/topic', got {self.name!r} "
                "(resolve relative names with node.resolve_topic_name first)"
            )
        if not isinstance(self.msgtype, str) or self.msgtype.count("/") != 2:
            raise ValueError(f"msgtype must look like 'pkg/msg/Type', got {self.msgtype!r}")
        if self.qos not in QOS_PRESETS:
            raise ValueError(f"qos must be one of {sorted(QOS_PRESETS)}, got {self.qos!r}")
        if self.depth is not None and (not isinstance(self.depth, int) or self.depth < 1):
            raise ValueError(f"depth must be a positive int, got {self.depth!r}")

    @property
    def history_depth(self) -> int:
        """The effective history depth."""
        return self.depth if self.depth is not None else QOS_PRESETS[self.qos][2]

    def offered_qos_profiles(self) -> list[dict[str, Any]]:
        """The ``offered_qos_profiles`` list as rosbag2 Jazzy writes it (v9 spelling)."""
        reliability, durability, _ = QOS_PRESETS[self.qos]
        return [
            {
                "history": "keep_last",
                "depth": self.history_depth,
                "reliability": reliability,
                "durability": durability,
                "deadline": dict(_INFINITE),
                "lifespan": dict(_INFINITE),
                "liveliness": "automatic",
                "liveliness_lease_duration": dict(_INFINITE),
                "avoid_ros_namespace_conventions": False,
            }
        ]


@dataclass(frozen=True)
class RecordedTopic:
    """A topic as a bag's metadata lists it.

    Attributes
    ----------
    info : TopicInfo
        Name, type and QoS preset.
    type_hash : str
        ``RIHS01_...`` type description hash ("" when the bag has none).
    qos_profiles : list of dict
        The ``offered_qos_profiles`` as recorded (kept verbatim when a bag is
        reindexed, so profiles outside the presets survive).
    message_count : int
        Messages on the topic.
    """

    info: TopicInfo
    type_hash: str
    qos_profiles: Any
    message_count: int = 0


def qos_from_profiles(profiles: Any) -> tuple[str, int | None]:
    """Map recorded QoS profiles (v9 strings or v8 integers) back to a preset and depth."""
    if isinstance(profiles, str):
        try:
            profiles = yaml.safe_load(profiles) if profiles.strip() else []
        except yaml.YAMLError:
            profiles = []
    if not isinstance(profiles, list) or not profiles or not isinstance(profiles[0], dict):
        return "reliable_volatile", None
    p = profiles[0]
    durability, reliability, history = p.get("durability"), p.get("reliability"), p.get("history")
    if durability in ("transient_local", 1):
        qos = "latched"
    elif reliability in ("best_effort", 2):
        qos = "best_effort"
    else:
        qos = "reliable_volatile"
    depth = p.get("depth")
    keep_last = history in ("keep_last", 1)
    if not (keep_last and isinstance(depth, int) and depth > 0) or depth == QOS_PRESETS[qos][2]:
        depth = None  # the preset's default: TopicInfo round-trips unchanged
    return qos, depth
