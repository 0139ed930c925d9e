"""Pairing by header stamp, one rule for the node's synchroniser, the map-bag reader and
offline replay: the message with the nearest stamp within the tolerance (exact when the
tolerance is 0); of two equally near, the earlier stamp; of equal stamps, the first given."""
from __future__ import annotations

import bisect
from typing import Generic, Iterable, List, Optional, Sequence, Tuple, TypeVar

T = TypeVar("T")


def nearest_index(stamps: Sequence[int], stamp: int, tolerance_ns: int) -> Optional[int]:
    """Index into the sorted ``stamps`` of the one paired with ``stamp``, or None."""
    i = bisect.bisect_left(stamps, stamp)
    best, best_d = None, None
    for j in (i - 1, i):
        if 0 <= j < len(stamps):
            d = abs(stamps[j] - stamp)
            if d <= tolerance_ns and (best_d is None or d < best_d):
                best, best_d = j, d
    return best


class StampIndex(Generic[T]):
    """Messages by stamp; ``find(stamp)`` the paired one (``nearest_index``) or None."""

    def __init__(self, items: Iterable[Tuple[int, T]], tolerance_ns: int) -> None:
        pairs = sorted(items, key=lambda it: it[0])  # stable: equal stamps keep their order
        self.stamps: List[int] = [int(s) for s, _ in pairs]
        self.items: List[T] = [m for _, m in pairs]
        self.tolerance_ns = int(tolerance_ns)

    def __len__(self) -> int:
        return len(self.stamps)

    def find(self, stamp: int) -> Optional[T]:
        i = nearest_index(self.stamps, int(stamp), self.tolerance_ns)
        return None if i is None else self.items[i]


__all__ = ["StampIndex", "nearest_index"]
