"""Synthetic OBJCD benchmark, the on-disk pair format, loaders, metrics and demo bags.

Public API (no rclpy, no torch):
  CATEGORIES                       class names; a category id indexes this tuple
  generate_pair / generate_location / generate_pairs / SynthConfig   in-memory samples
  PairSample                       the typed pair sample
  DatasetWriter, load_dataset      write / read the format of docs/dataset.md
  validate_dataset                 every problem of a dataset folder
  matching_accuracy, matching_counts, AccuracyMeter   the paper's matching metric

Names are imported on first use, so ``objcd --help`` does not load OpenCV/SciPy.
"""
from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS = {
    "CATEGORIES": "categories", "CATEGORY_IDS": "categories", "STATUSES": "categories",
    "category_id": "categories", "Dataset": "dataset", "DatasetWriter": "dataset",
    "load_dataset": "dataset", "SynthConfig": "generator", "generate_location": "generator",
    "generate_pair": "generator", "generate_pairs": "generator", "AccuracyMeter": "metrics",
    "matching_accuracy": "metrics", "matching_counts": "metrics", "PairSample": "sample",
    "Problem": "validate", "validate_dataset": "validate",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
