"""``objcd synth-report``: statistics and trivial-matcher accuracy of a dataset, per set."""
from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from .dataset import Dataset
from .matchers import match_colour_histogram, match_nearest_centre
from .metrics import AccuracyMeter


@dataclass
class SetStats:
    pairs: int = 0
    objects: list[int] = field(default_factory=list)  # per image
    categories: Counter = field(default_factory=Counter)
    changed: int = 0
    total: int = 0
    matched_pairs: int = 0
    unmatched: int = 0
    centre: AccuracyMeter = field(default_factory=AccuracyMeter)
    histogram: AccuracyMeter = field(default_factory=AccuracyMeter)


def compute_report(ds: Dataset, limit: Optional[int] = None) -> dict[str, SetStats]:
    """Per-set statistics (key "all" plus one per set id found)."""
    stats: dict[str, SetStats] = defaultdict(SetStats)
    n = len(ds) if limit is None else min(limit, len(ds))
    for k in range(n):
        s = ds[k]
        for key in ("all", f"#{s.set_id}" if s.set_id is not None else "#?"):
            st = stats[key]
            st.pairs += 1
            for boxes, labels, changed in ((s.boxes0, s.labels0, s.changed0), (s.boxes1, s.labels1, s.changed1)):
                st.objects.append(len(boxes))
                st.categories.update(ds.categories[int(c)] for c in labels)
                st.changed += int(changed.sum())
                st.total += len(boxes)
            st.matched_pairs += len(s.matches)
            st.unmatched += len(s.boxes0) + len(s.boxes1) - 2 * len(s.matches)
            n0, n1 = len(s.boxes0), len(s.boxes1)
            st.centre.update(match_nearest_centre(s.boxes0, s.boxes1), s.matches, n0, n1)
            st.histogram.update(match_colour_histogram(s.image0, s.boxes0, s.image1, s.boxes1), s.matches, n0, n1)
    order = ["all"] + sorted(k for k in stats if k != "all")
    return {k: stats[k] for k in order}


def format_report(stats: dict[str, SetStats], categories: Sequence[str]) -> str:
    """Markdown tables of the report."""
    lines = ["| set | pairs | objects/image (mean, p10-p90) | changed share | unmatched share "
             "| acc. nearest centre | acc. nearest colour hist. |",
             "|---|---|---|---|---|---|---|"]
    for key, st in stats.items():
        obj = np.array(st.objects) if st.objects else np.zeros(1)
        pairs_total = st.matched_pairs + st.unmatched
        lines.append(f"| {key} | {st.pairs} | {obj.mean():.1f} ({np.percentile(obj, 10):.0f}-{np.percentile(obj, 90):.0f}) "
                     f"| {st.changed / max(st.total, 1):.3f} | {st.unmatched / max(pairs_total, 1):.3f} "
                     f"| {st.centre.value:.3f} | {st.histogram.value:.3f} |")
    allc = stats["all"].categories if "all" in stats else Counter()
    tot = max(sum(allc.values()), 1)
    lines += ["", "| category | share of objects |", "|---|---|"]
    for c in categories:
        lines.append(f"| {c} | {allc.get(c, 0) / tot:.3f} |")
    lines += ["", "changed share: changed objects / all annotated objects (both views); "
              "unmatched share: (i, phi) and (phi, j) pairs / all ground-truth pairs; "
              "accuracy: the paper's matching accuracy with unmatched pairs included, on ground-truth boxes."]
    return "\n".join(lines)
