"""The rosbags typestore every bag in objcd_ros is read and written with (no rclpy):
ROS 2 Jazzy's standard messages plus vision_msgs and objcd_msgs registered from their
.msg files (installed share folders first, then the source tree's interfaces/)."""
from __future__ import annotations

import os
from pathlib import Path

_OUR_PACKAGES = ("vision_msgs", "objcd_msgs")


def _msg_dirs(package: str) -> list[Path]:
    """Where ``package``'s .msg files are: installed share dirs first (what rclpy uses), then the source tree."""
    dirs = [Path(p) / "share" / package / "msg" for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    import sys

    dirs.append(Path(sys.prefix) / "share" / package / "msg")
    dirs.append(Path(__file__).resolve().parents[2] / "interfaces" / package / "msg")
    return [d for d in dirs if d.is_dir() and any(d.glob("*.msg"))]


def typestore():
    """A rosbags Jazzy typestore with vision_msgs and objcd_msgs registered from their .msg files."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    add: dict = {}
    for pkg in _OUR_PACKAGES:
        dirs = _msg_dirs(pkg)
        if not dirs:
            continue
        for f in sorted(dirs[0].glob("*.msg")):
            add.update(get_types_from_msg(f.read_text(), f"{pkg}/msg/{f.stem}"))
    ts.register(add)
    return ts
