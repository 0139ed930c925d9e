"""``objcd synth-bag``: a rosbag2 of a map run and a later live run over one street.

Map run (day 0): keyframes every ``keyframe_spacing`` metres on
``/map/camera/{image_raw,camera_info,pose}``. Live run (one day later): 10 Hz on
``/camera/{image_raw,camera_info,pose}`` with viewpoint offsets from the map
run (lateral shift, yaw/pitch/roll wobble). Poses are ``T_map_cam`` of the
optical frame (geometry_msgs/PoseStamped, frame_id "map"); messages of a frame
share one header stamp. The ground-truth sidecar JSON lists, per live frame,
the associated (nearest) keyframe and every object visible in either image with
its status (UNCHANGED / CHANGED / APPEARED / DISAPPEARED) and boxes.
Written with rosbags only (pure Python, no rclpy).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .camera import camera_pose, intrinsics
from .categories import APPEARED, CHANGED, DISAPPEARED, UNCHANGED
from .generator import annotate_view
from .render import place_scene, render_view
from .scene import ADDED, REMOVED, REPLACED, generate_scene

MAP_TOPICS = {"image": "/map/camera/image_raw", "info": "/map/camera/camera_info", "pose": "/map/camera/pose"}
LIVE_TOPICS = {"image": "/camera/image_raw", "info": "/camera/camera_info", "pose": "/camera/pose"}
MAP_FRAME_ID = "map_camera_optical_frame"
LIVE_FRAME_ID = "camera_optical_frame"
MAP_START_NS = 1_700_000_000 * 10**9  # day 0
LIVE_START_NS = MAP_START_NS + 86_400 * 10**9 + 3_600 * 10**9  # one day and an hour later
LIVE_PERIOD_NS = 100_000_000  # 10 Hz
_STATUS = {ADDED: APPEARED, REMOVED: DISAPPEARED, REPLACED: CHANGED, "unchanged": UNCHANGED}


@dataclass
class BagConfig:
    width: int = 384
    height: int = 192
    hfov_deg: float = 90.0
    live_frames: int = 20
    keyframe_spacing: float = 3.0
    speed: float = 6.0  # live run, m/s
    seed: int = 0
    storage: str = "mcap"
    min_area: int = 30


def _quat(R: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return float(x), float(y), float(z), float(w)


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 10**9, "nanosec": ns % 10**9}


class _Msgs:
    """Builds and serializes the three message types with the Jazzy typestore."""

    def __init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_JAZZY)
        t = self.ts.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.Image, self.Info = t["sensor_msgs/msg/Image"], t["sensor_msgs/msg/CameraInfo"]
        self.Roi, self.PoseStamped = t["sensor_msgs/msg/RegionOfInterest"], t["geometry_msgs/msg/PoseStamped"]
        self.Pose, self.Point, self.Quat = (t["geometry_msgs/msg/Pose"], t["geometry_msgs/msg/Point"],
                                            t["geometry_msgs/msg/Quaternion"])

    def header(self, ns: int, frame: str):
        return self.Header(stamp=self.Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    def image(self, ns: int, frame: str, bgr: np.ndarray) -> bytes:
        h, w = bgr.shape[:2]
        msg = self.Image(header=self.header(ns, frame), height=h, width=w, encoding="bgr8", is_bigendian=0,
                         step=3 * w, data=np.ascontiguousarray(bgr).reshape(-1))
        return self.ts.serialize_cdr(msg, self.Image.__msgtype__)

    def info(self, ns: int, frame: str, K: np.ndarray, w: int, h: int) -> bytes:
        P = np.zeros((3, 4))
        P[:3, :3] = K
        msg = self.Info(header=self.header(ns, frame), height=h, width=w, distortion_model="plumb_bob",
                        d=np.zeros(5), k=K.reshape(-1).astype(np.float64), r=np.eye(3).reshape(-1),
                        p=P.reshape(-1), binning_x=0, binning_y=0,
                        roi=self.Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        return self.ts.serialize_cdr(msg, self.Info.__msgtype__)

    def pose(self, ns: int, T: np.ndarray) -> bytes:
        x, y, z, w = _quat(T[:3, :3])
        msg = self.PoseStamped(header=self.header(ns, "map"), pose=self.Pose(
            position=self.Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=self.Quat(x=x, y=y, z=z, w=w)))
        return self.ts.serialize_cdr(msg, self.PoseStamped.__msgtype__)


def _objects(scene, key_ann, live_ann) -> list[dict[str, Any]]:
    """Ground truth of one (keyframe, live) pair: every object visible in either image."""
    kb = {int(i): b for i, b in zip(key_ann.ids, key_ann.boxes)}
    lb = {int(i): b for i, b in zip(live_ann.ids, live_ann.boxes)}
    out = []
    for iid in sorted(set(kb) | set(lb)):
        slot = scene.slot(iid)
        out.append({"id": iid, "status": _STATUS[slot.status],
                    "category_keyframe": slot.categories[0], "category_live": slot.categories[1],
                    "box_keyframe": None if iid not in kb else [round(float(v), 1) for v in kb[iid]],
                    "box_live": None if iid not in lb else [round(float(v), 1) for v in lb[iid]],
                    "matched": iid in kb and iid in lb})
    return out


def write_demo_bag(out: str | Path, cfg: Optional[BagConfig] = None,
                   sidecar: Optional[str | Path] = None) -> dict[str, Any]:
    """Render the drive and write the bag and its ground-truth sidecar; returns a summary."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    cfg = cfg or BagConfig()
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists already; rosbag2 output must be a new folder")
    if cfg.storage not in ("mcap", "sqlite3"):
        raise ValueError(f"storage must be mcap or sqlite3, got {cfg.storage!r}")
    if cfg.live_frames < 1 or cfg.keyframe_spacing <= 0 or cfg.speed <= 0:
        raise ValueError("live frames, keyframe spacing and speed must be positive")
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 7]))
    drive = (cfg.live_frames - 1) * cfg.speed * LIVE_PERIOD_NS / 1e9
    scene = generate_scene(rng, (-2.0, drive + 75.0))
    placed = place_scene(scene)
    K = intrinsics(cfg.width, cfg.height, cfg.hfov_deg)
    size = (cfg.width, cfg.height)
    r = scene.layout.road_half
    y_map = -0.5 * r
    # map run: keyframes along the lane centre, slight heading noise
    key_x = np.arange(-cfg.keyframe_spacing, drive + cfg.keyframe_spacing + 1e-6, cfg.keyframe_spacing)
    keys = []
    for k, x in enumerate(key_x):
        T = camera_pose(float(x), y_map + rng.normal(0, 0.1), 1.5, yaw=math.radians(rng.normal(0, 1.0)))
        ns = MAP_START_NS + int(k * cfg.keyframe_spacing / 8.0 * 1e9)  # map car drove at 8 m/s
        view = render_view(scene, 0, K, T, size, rng, placed=placed)
        keys.append({"ns": ns, "T": T, "view": view, "ann": annotate_view(view.instances, cfg.min_area, 3)})
    # live run: another lane position, yaw/pitch/roll wobble
    phase = rng.uniform(0, 2 * math.pi)
    lives = []
    for i in range(cfg.live_frames):
        t = i * LIVE_PERIOD_NS / 1e9
        x = cfg.speed * t
        yaw = math.radians(12.0 * math.sin(0.9 * t + phase))
        T = camera_pose(x, y_map + 0.8 * math.sin(0.5 * t + phase), 1.45 + 0.05 * math.sin(3 * t),
                        roll=math.radians(1.5 * math.sin(2.1 * t)), pitch=math.radians(1.0 * math.sin(1.7 * t)),
                        yaw=yaw)
        view = render_view(scene, 1, K, T, size, rng, placed=placed)
        key = min(keys, key=lambda kf: abs(kf["T"][0, 3] - x))
        lives.append({"ns": LIVE_START_NS + i * LIVE_PERIOD_NS, "T": T, "view": view, "key": key,
                      "ann": annotate_view(view.instances, cfg.min_area, 3)})

    msgs = _Msgs()
    plugin = StoragePlugin.MCAP if cfg.storage == "mcap" else StoragePlugin.SQLITE3
    count = 0
    with Writer(out, version=9, storage_plugin=plugin) as writer:
        conns = {}
        for prefix, topics in (("map", MAP_TOPICS), ("live", LIVE_TOPICS)):
            conns[prefix] = {
                "info": writer.add_connection(topics["info"], msgs.Info.__msgtype__, typestore=msgs.ts),
                "image": writer.add_connection(topics["image"], msgs.Image.__msgtype__, typestore=msgs.ts),
                "pose": writer.add_connection(topics["pose"], msgs.PoseStamped.__msgtype__, typestore=msgs.ts)}
        for prefix, frames, frame_id in (("map", keys, MAP_FRAME_ID), ("live", lives, LIVE_FRAME_ID)):
            c = conns[prefix]
            for fr in frames:
                ns = fr["ns"]
                writer.write(c["info"], ns, msgs.info(ns, frame_id, K, cfg.width, cfg.height))
                writer.write(c["image"], ns, msgs.image(ns, frame_id, fr["view"].image))
                writer.write(c["pose"], ns, msgs.pose(ns, fr["T"]))
                count += 3
    gt = {
        "bag": out.name, "storage": cfg.storage, "config": asdict(cfg),
        "topics": {"map": MAP_TOPICS, "live": LIVE_TOPICS},
        "frame_ids": {"map": MAP_FRAME_ID, "live": LIVE_FRAME_ID, "pose": "map"},
        "statuses": [UNCHANGED, CHANGED, APPEARED, DISAPPEARED],
        "K": K.tolist(),
        "keyframes": [{"stamp": _stamp(k["ns"]), "stamp_ns": k["ns"], "T_map_cam": np.round(k["T"], 9).tolist()}
                      for k in keys],
        "frames": [{"stamp": _stamp(f["ns"]), "stamp_ns": f["ns"], "keyframe_stamp_ns": f["key"]["ns"],
                    "T_map_cam": np.round(f["T"], 9).tolist(),
                    "objects": _objects(scene, f["key"]["ann"], f["ann"])} for f in lives],
    }
    side = Path(sidecar) if sidecar else out.with_name(out.name + ".gt.json")
    side.write_text(json.dumps(gt, indent=1) + "\n")
    nbytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"messages": count, "keyframes": len(keys), "live_frames": len(lives), "bytes": nbytes,
            "sidecar": str(side)}
