"""Object categories ("things") of the OBJCD benchmark and change statuses.

``CATEGORIES`` is the single list of class names; a category id is an index into
it. Models that need a background class should add it themselves (e.g. as 0 with
``id + 1`` for the rest); the dataset format never stores a background class.
"""
from __future__ import annotations

CATEGORIES: tuple[str, ...] = (
    "traffic_sign",
    "traffic_light",
    "street_light",
    "billboard",
    "bus_stop",
    "trash_bin",
    "car",
    "bench",
    "bollard",
    "traffic_cone",
    "pedestrian",
)

CATEGORY_IDS: dict[str, int] = {name: i for i, name in enumerate(CATEGORIES)}

# Per-object change status between the map keyframe (t0) and the live frame (t1);
# the names match objcd_msgs/ObjectChange.
UNCHANGED = "UNCHANGED"
CHANGED = "CHANGED"  # replaced: another category or appearance at the same place
APPEARED = "APPEARED"  # added at t1
DISAPPEARED = "DISAPPEARED"  # removed after t0
STATUSES: tuple[str, ...] = (UNCHANGED, CHANGED, APPEARED, DISAPPEARED)


def category_id(name: str) -> int:
    """The id of a category name; ValueError for unknown names."""
    try:
        return CATEGORY_IDS[name]
    except KeyError:
        raise ValueError(f"unknown category {name!r}; known: {', '.join(CATEGORIES)}") from None
