"""Per-object change status codes, identical to ``objcd_msgs/ObjectChange``."""
from __future__ import annotations

from enum import IntEnum


class ChangeStatus(IntEnum):
    """Status of one object; values match the ``objcd_msgs/ObjectChange`` constants."""

    UNCHANGED = 0  # matched, change distance d <= threshold
    CHANGED = 1  # matched, d > threshold
    APPEARED = 2  # live object without a keyframe match
    DISAPPEARED = 3  # keyframe object without a live match
