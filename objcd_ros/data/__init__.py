"""Synthetic OBJCD benchmark, the on-disk pair format, loaders, metrics and demo bags.

Public API (no rclpy, no torch):
  CATEGORIES                       class names; a category id indexes this tuple
  generate_pair / generate_location / generate_pairs / SynthConfig   in-memory samples
  PairSample                       the typed pair sample
  DatasetWriter, load_dataset      write / read the format of docs/dataset.md
  validate_dataset                 every problem of a dataset folder
  matching_accuracy, matching_counts, AccuracyMeter   the paper's matching metric
"""
from .categories import CATEGORIES, CATEGORY_IDS, STATUSES, category_id
from .dataset import Dataset, DatasetWriter, load_dataset
from .generator import SynthConfig, generate_location, generate_pair, generate_pairs
from .metrics import AccuracyMeter, matching_accuracy, matching_counts
from .sample import PairSample
from .validate import Problem, validate_dataset

__all__ = [
    "CATEGORIES", "CATEGORY_IDS", "STATUSES", "category_id", "Dataset", "DatasetWriter", "load_dataset",
    "SynthConfig", "generate_location", "generate_pair", "generate_pairs", "AccuracyMeter",
    "matching_accuracy", "matching_counts", "PairSample", "Problem", "validate_dataset",
]
