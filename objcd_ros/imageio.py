"""Reading image files with one clear error (used by the CLI and the dataset loader)."""
from __future__ import annotations

from pathlib import Path
from typing import Union

import cv2
import numpy as np


def read_image(path: Union[str, Path], flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """``cv2.imread`` that raises FileNotFoundError naming the file instead of returning None."""
    img = cv2.imread(str(path), flags)
    if img is None:
        raise FileNotFoundError(f"cannot read image {str(path)!r}")
    return img
