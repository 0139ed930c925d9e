"""The demo map + drive bags (shared by scripts/demo and bench/replay.py; no rclpy)."""
from __future__ import annotations

from pathlib import Path

from ..data.synth_bag import GROUND_TRUTH, BagConfig, write_demo_bags

# 640x360 at 10 Hz, 4 s of drive at 6 m/s past map keyframes every 3 m; ground-truth
# boxes included as Detection2DArray for the external-detections input.
DEMO_BAG = BagConfig(width=640, height=360, live_frames=40, keyframe_spacing=3.0, speed=6.0, seed=0,
                     detections=True)


def ensure_demo_bags(folder: str | Path, cfg: BagConfig = DEMO_BAG) -> dict[str, Path]:
    """``folder/map``, ``folder/drive`` and ``folder/ground_truth.json``, written if any is missing."""
    folder = Path(folder)
    paths = {"map": folder / "map", "drive": folder / "drive", "ground_truth": folder / GROUND_TRUTH}
    if not all(p.exists() for p in paths.values()):
        import shutil

        for key in ("map", "drive"):
            if paths[key].exists():
                shutil.rmtree(paths[key])
        write_demo_bags(folder, cfg)
    return paths
