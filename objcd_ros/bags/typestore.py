"""The rosbags typestore every bag in objcd_ros is read and written with (no rclpy):
ROS 2 Jazzy's standard messages plus vision_msgs and objcd_msgs registered from their
.msg files (installed share folders first, then the source tree's interfaces/)."""
from __future__ import annotations

import functools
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


@functools.lru_cache(maxsize=8)
def _parsed_types(sources: tuple) -> dict:
    """The type definitions parsed from ``sources`` ((path, mtime_ns) of .msg files); cached because
    parsing them is most of a typestore's cost (0.26 s, once per bag reader otherwise)."""
    from rosbags.typesys import get_types_from_msg

    add: dict = {}
    for path, _ in sources:
        f = Path(path)
        add.update(get_types_from_msg(f.read_text(), f"{f.parent.parent.name}/msg/{f.stem}"))
    return add


def _our_msg_files() -> tuple:
    """(path, mtime_ns) of our packages' .msg files, the first folder per package that has them."""
    out = []
    for pkg in _OUR_PACKAGES:
        dirs = _msg_dirs(pkg)
        if dirs:
            out.extend((str(f), f.stat().st_mtime_ns) for f in sorted(dirs[0].glob("*.msg")))
    return tuple(out)


def typestore():
    """A rosbags Jazzy typestore with vision_msgs and objcd_msgs registered from their .msg files
    (a new store each call: callers register a bag's own types into it)."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(dict(_parsed_types(_our_msg_files())))
    return ts
