"""Per-object change status codes, identical to the ``objcd_msgs/ObjectChange`` constants.

0 is UNKNOWN so that a default-constructed message (or a zero-filled array) says
nothing rather than "unchanged".
"""
from __future__ import annotations

from enum import IntEnum


class ChangeStatus(IntEnum):
    """Status of one object; values match the ``objcd_msgs/ObjectChange`` constants."""

    UNKNOWN = 0  # not decided (default-constructed)
    UNCHANGED = 1  # matched, change distance d <= threshold
    CHANGED = 2  # matched, d > threshold
    APPEARED = 3  # live object without a keyframe match
    DISAPPEARED = 4  # keyframe object without a live match, and it could have been seen
    OUT_OF_VIEW = 5  # keyframe object without a live match that the live camera could not see (poses)
