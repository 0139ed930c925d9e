"""``objcd synth-report``: statistics and difficulty of a dataset, per viewpoint set.

Difficulty is measured with matchers on ground-truth boxes that never reject
(like the paper's NN baseline): nearest box centre, nearest colour histogram,
the category-gated appearance nearest neighbour (NN; appearance = normalised
cross-correlation of 16 x 16 colour thumbnails of the box crops), the same weighted by the
paper's epipolar term with mu = 2 and the ground-truth F (ENN), the ceiling of
any category-gated matcher that never rejects, and the same-category ambiguity
rate (true matches whose nearest same-category appearance candidate is wrong).
"""
from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from .dataset import Dataset
from .matchers import (ambiguity, appearance_cost, greedy_nearest, histogram_cost, match_gated_enn,
                       match_gated_nn, match_nearest_centre, no_reject_ceiling)
from .metrics import AccuracyMeter

REASON_ORDER = ("out_of_view", "occluded", "too_small", "removed", "added")
PAPER_NN = {"#1": 0.770, "#2": 0.645, "#3": 0.644, "#4": 0.581}
PAPER_ENN = {"#1": 0.761, "#2": 0.662, "#3": 0.662, "#4": 0.643}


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
    nn: AccuracyMeter = field(default_factory=AccuracyMeter)
    enn: AccuracyMeter = field(default_factory=AccuracyMeter)
    ceiling: AccuracyMeter = field(default_factory=AccuracyMeter)
    ambiguous: int = 0
    ambiguity_total: int = 0
    reasons: Counter = field(default_factory=Counter)  # unmatched objects by reason
    ignore: list[int] = field(default_factory=list)  # ignore regions per image (when present)

    @property
    def ambiguity(self) -> float:
        return self.ambiguous / self.ambiguity_total if self.ambiguity_total else float("nan")


def compute_report(ds: Dataset, limit: Optional[int] = None) -> dict[str, SetStats]:
    """Per-set statistics (key "all" plus one per set id found)."""
    stats: dict[str, SetStats] = defaultdict(SetStats)
    n = len(ds) if limit is None else min(limit, len(ds))
    for k in range(n):
        s = ds[k]
        n0, n1 = len(s.boxes0), len(s.boxes1)
        app = appearance_cost(s.image0, s.boxes0, s.image1, s.boxes1)
        hist = histogram_cost(s.image0, s.boxes0, s.image1, s.boxes1)
        preds = {"centre": match_nearest_centre(s.boxes0, s.boxes1), "histogram": greedy_nearest(hist),
                 "nn": match_gated_nn(app, s.labels0, s.labels1),
                 "enn": match_gated_enn(app, s.F, s.boxes0, s.boxes1, s.labels0, s.labels1)}
        ceil = no_reject_ceiling(s.labels0, s.labels1, s.matches)
        amb = ambiguity(app, s.labels0, s.labels1, s.matches)
        um = s.unmatched()
        for key in ("all", f"#{s.set_id}" if s.set_id is not None else "#?"):
            st = stats[key]
            st.pairs += 1
            for boxes, labels, changed in ((s.boxes0, s.labels0, s.changed0), (s.boxes1, s.labels1, s.changed1)):
                st.objects.append(len(boxes))
                st.categories.update(ds.categories[int(c)] for c in labels)
                st.changed += int(changed.sum())
                st.total += len(boxes)
            st.matched_pairs += len(s.matches)
            st.unmatched += n0 + n1 - 2 * len(s.matches)
            for name, pred in preds.items():
                getattr(st, name).update(pred, s.matches, n0, n1)
            st.ceiling.correct += ceil[0]
            st.ceiling.total += ceil[1]
            st.ambiguous += amb[0]
            st.ambiguity_total += amb[1]
            for v in (0, 1):
                reasons = getattr(s, f"reasons{v}")
                if reasons is not None:
                    st.reasons.update(reasons[i] or "?" for i in um[v])
                ign = getattr(s, f"ignore{v}")
                if ign is not None:
                    st.ignore.append(len(ign))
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
    lines += ["", "| set | NN (gated appearance) | ENN (NN x epipolar, mu=2) | ENN - NN | no-reject ceiling "
              "| same-category ambiguity | paper NN | paper ENN |", "|---|---|---|---|---|---|---|---|"]
    for key, st in stats.items():
        pn, pe = PAPER_NN.get(key), PAPER_ENN.get(key)
        lines.append(f"| {key} | {st.nn.value:.3f} | {st.enn.value:.3f} | {st.enn.value - st.nn.value:+.3f} "
                     f"| {st.ceiling.value:.3f} | {st.ambiguity:.3f} | {'' if pn is None else f'{pn:.3f}'} "
                     f"| {'' if pe is None else f'{pe:.3f}'} |")
    if any(st.reasons for st in stats.values()):
        lines += ["", "| set | unmatched objects | " + " | ".join(REASON_ORDER) + " | ignore regions/image |",
                  "|---|---|" + "---|" * (len(REASON_ORDER) + 1)]
        for key, st in stats.items():
            tot = max(sum(st.reasons.values()), 1)
            ign = f"{np.mean(st.ignore):.1f}" if st.ignore else "-"
            lines.append(f"| {key} | {sum(st.reasons.values())} | "
                         + " | ".join(f"{st.reasons.get(r, 0) / tot:.3f}" for r in REASON_ORDER) + f" | {ign} |")
    allc = stats["all"].categories if "all" in stats else Counter()
    tot = max(sum(allc.values()), 1)
    lines += ["", "| category | share of objects |", "|---|---|"]
    for c in categories:
        lines.append(f"| {c} | {allc.get(c, 0) / tot:.3f} |")
    lines += ["", "changed share: changed objects / all annotated objects (both views); "
              "unmatched share: (i, phi) and (phi, j) pairs / all ground-truth pairs; "
              "accuracy: the paper's matching accuracy with unmatched pairs included, on ground-truth boxes; "
              "NN / ENN: category-gated, appearance = NCC of 16x16 colour thumbnails of the box crops, "
              "greedy one-to-one without a threshold, "
              "ENN weighted by exp(-D^2 / 2 mu^2) with the ground-truth F; ceiling: best category-gated "
              "matcher that never rejects; ambiguity: share of true same-category matches (both views) whose "
              "nearest same-category appearance candidate is wrong; reasons: share of unmatched objects."]
    return "\n".join(lines)
