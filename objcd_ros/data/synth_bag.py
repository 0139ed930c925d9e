"""``objcd synth-bag``: rosbag2 bags of a map run and a later drive over one street.

Map run (day 0): keyframes every ``keyframe_spacing`` metres on
``/map/camera/{image_raw,camera_info,pose}``. Drive (one day later): 10 Hz on
``/camera/{image_raw,camera_info,pose}`` with viewpoint offsets from the map
run (lateral shift, yaw/pitch/roll wobble). Poses are ``T_map_cam`` of the
optical frame (geometry_msgs/PoseStamped, frame_id "map"); messages of a frame
share one header stamp, which is also the bag time.

``write_demo_bags(DIR)`` writes ``DIR/map`` and ``DIR/drive`` as two bags (each
short: no day-long gap to play through) and ``DIR/ground_truth.json``;
``write_demo_bag(BAG)`` writes both runs into one bag. The ground truth lists
every keyframe's objects and, per drive frame, the associated (nearest)
keyframe and every object visible in either image with its status (UNCHANGED /
CHANGED / APPEARED / DISAPPEARED) and boxes; ``bad_frames`` adds drive frames
the node must skip (unknown encoding, truncated data, no keyframe nearby),
listed separately; ``detections`` adds the ground-truth boxes as
vision_msgs/Detection2DArray on ``/camera/detections`` and ``/map/camera/detections``
(for change_node's external-detections input). Written with rosbags only (pure
Python, no rclpy).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..bags.typestore import typestore
from .camera import camera_pose, intrinsics
from .categories import APPEARED, CHANGED, DISAPPEARED, UNCHANGED
from .generator import annotate_view
from .render import place_scene, render_view
from .scene import ADDED, REMOVED, REPLACED, generate_scene

MAP_TOPICS = {"image": "/map/camera/image_raw", "info": "/map/camera/camera_info", "pose": "/map/camera/pose",
              "detections": "/map/camera/detections"}
LIVE_TOPICS = {"image": "/camera/image_raw", "info": "/camera/camera_info", "pose": "/camera/pose",
               "detections": "/camera/detections"}
MAP_FRAME_ID = "map_camera_optical_frame"
LIVE_FRAME_ID = "camera_optical_frame"
MAP_START_NS = 1_700_000_000 * 10**9  # day 0
LIVE_START_NS = MAP_START_NS + 86_400 * 10**9 + 3_600 * 10**9  # one day and an hour later
LIVE_PERIOD_NS = 100_000_000  # 10 Hz
GROUND_TRUTH = "ground_truth.json"
BAD_KINDS = ("unknown_encoding", "truncated_data", "no_keyframe")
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
    bad_frames: bool = False  # add one drive frame of every BAD_KINDS (between good frames)
    detections: bool = False  # also write the ground-truth boxes as vision_msgs/Detection2DArray

    def check(self) -> None:
        if self.storage not in ("mcap", "sqlite3"):
            raise ValueError(f"storage must be mcap or sqlite3, got {self.storage!r}")
        if self.live_frames < 1 or self.keyframe_spacing <= 0 or self.speed <= 0:
            raise ValueError("live frames, keyframe spacing and speed must be positive")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"image size must be at least 16x16, got {self.width}x{self.height}")


def _quat(R: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return float(x), float(y), float(z), float(w)


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 10**9, "nanosec": ns % 10**9}


class _Msgs:
    """Builds and serializes the three message types with the Jazzy typestore."""

    def __init__(self) -> None:
        self.ts = typestore()
        t = self.ts.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.Image, self.Info = t["sensor_msgs/msg/Image"], t["sensor_msgs/msg/CameraInfo"]
        self.Roi, self.PoseStamped = t["sensor_msgs/msg/RegionOfInterest"], t["geometry_msgs/msg/PoseStamped"]
        self.Pose, self.Point, self.Quat = (t["geometry_msgs/msg/Pose"], t["geometry_msgs/msg/Point"],
                                            t["geometry_msgs/msg/Quaternion"])

    def header(self, ns: int, frame: str):
        return self.Header(stamp=self.Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    def image(self, ns: int, frame: str, bgr: np.ndarray, encoding: str = "bgr8", step: int = 0,
              data: Optional[np.ndarray] = None) -> bytes:
        h, w = bgr.shape[:2]
        data = np.ascontiguousarray(bgr).reshape(-1) if data is None else data
        msg = self.Image(header=self.header(ns, frame), height=h, width=w, encoding=encoding, is_bigendian=0,
                         step=step or 3 * w, data=data)
        return self.ts.serialize_cdr(msg, self.Image.__msgtype__)

    def info(self, ns: int, frame: str, K: np.ndarray, w: int, h: int) -> bytes:
        P = np.zeros((3, 4))
        P[:3, :3] = K
        msg = self.Info(header=self.header(ns, frame), height=h, width=w, distortion_model="plumb_bob",
                        d=np.zeros(5), k=K.reshape(-1).astype(np.float64), r=np.eye(3).reshape(-1),
                        p=P.reshape(-1), binning_x=0, binning_y=0,
                        roi=self.Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        return self.ts.serialize_cdr(msg, self.Info.__msgtype__)

    def detections(self, ns: int, frame: str, ann, scene, epoch: int) -> bytes:
        """Ground-truth boxes of one view as a Detection2DArray (class = category, score 1, id = instance)."""
        t = self.ts.types
        hdr = self.header(ns, frame)
        dets = []
        for iid, b in zip(ann.ids, ann.boxes):
            x0, y0, x1, y1 = (float(v) for v in b)
            hyp = t["vision_msgs/msg/ObjectHypothesisWithPose"](
                hypothesis=t["vision_msgs/msg/ObjectHypothesis"](
                    class_id=str(scene.slot(int(iid)).categories[epoch]), score=1.0),
                pose=t["geometry_msgs/msg/PoseWithCovariance"](
                    pose=self.Pose(position=self.Point(x=0.0, y=0.0, z=0.0),
                                   orientation=self.Quat(x=0.0, y=0.0, z=0.0, w=1.0)),
                    covariance=np.zeros(36)))
            box = t["vision_msgs/msg/BoundingBox2D"](
                center=t["vision_msgs/msg/Pose2D"](position=t["vision_msgs/msg/Point2D"](
                    x=(x0 + x1) / 2, y=(y0 + y1) / 2), theta=0.0), size_x=x1 - x0, size_y=y1 - y0)
            dets.append(t["vision_msgs/msg/Detection2D"](header=hdr, results=[hyp], bbox=box, id=str(int(iid))))
        msg = t["vision_msgs/msg/Detection2DArray"](header=hdr, detections=dets)
        return self.ts.serialize_cdr(msg, "vision_msgs/msg/Detection2DArray")

    def pose(self, ns: int, T: np.ndarray) -> bytes:
        x, y, z, w = _quat(T[:3, :3])
        msg = self.PoseStamped(header=self.header(ns, "map"), pose=self.Pose(
            position=self.Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=self.Quat(x=x, y=y, z=z, w=w)))
        return self.ts.serialize_cdr(msg, self.PoseStamped.__msgtype__)


def _box(b) -> list[float]:
    return [round(float(v), 1) for v in b]


def _objects(scene, key_ann, live_ann) -> list[dict[str, Any]]:
    """Ground truth of one (keyframe, live) pair: every object visible in either image."""
    kb = {int(i): b for i, b in zip(key_ann.ids, key_ann.boxes)}
    lb = {int(i): b for i, b in zip(live_ann.ids, live_ann.boxes)}
    out = []
    for iid in sorted(set(kb) | set(lb)):
        slot = scene.slot(iid)
        out.append({"id": iid, "status": _STATUS[slot.status],
                    "category_keyframe": slot.categories[0], "category_live": slot.categories[1],
                    "box_keyframe": None if iid not in kb else _box(kb[iid]),
                    "box_live": None if iid not in lb else _box(lb[iid]),
                    "matched": iid in kb and iid in lb})
    return out


@dataclass
class _Drive:
    cfg: BagConfig
    K: np.ndarray
    scene: Any
    keys: list
    lives: list
    bad: list


def _render(cfg: BagConfig) -> _Drive:
    """Render the map run, the drive and (optionally) the bad frames."""
    cfg.check()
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
    # drive: another lane position, yaw/pitch/roll wobble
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
    bad = []
    if cfg.bad_frames:  # half-way between good frames, spread over the drive
        n = len(lives)
        for j, kind in enumerate(BAD_KINDS):
            src = lives[min(n - 1, (j + 1) * n // (len(BAD_KINDS) + 1))]
            T = src["T"].copy()
            if kind == "no_keyframe":
                T[0, 3] += 500.0  # far beyond the map's last keyframe
            bad.append({"ns": src["ns"] + LIVE_PERIOD_NS // 2, "T": T, "view": src["view"], "kind": kind,
                        "ann": src["ann"]})
    return _Drive(cfg, K, scene, keys, lives, bad)


def _write_run(writer, msgs: _Msgs, topics: dict, frame_id: str, frames: list, d: _Drive, epoch: int) -> int:
    """Write frames (info, image, pose [, detections] per stamp) on one camera's topics; returns the count."""
    w, h = d.cfg.width, d.cfg.height
    c = {"info": writer.add_connection(topics["info"], msgs.Info.__msgtype__, typestore=msgs.ts),
         "image": writer.add_connection(topics["image"], msgs.Image.__msgtype__, typestore=msgs.ts),
         "pose": writer.add_connection(topics["pose"], msgs.PoseStamped.__msgtype__, typestore=msgs.ts)}
    if d.cfg.detections:
        c["detections"] = writer.add_connection(topics["detections"], "vision_msgs/msg/Detection2DArray",
                                                typestore=msgs.ts)
    count = 0
    for fr in sorted(frames, key=lambda f: f["ns"]):
        ns, img, kind = fr["ns"], fr["view"].image, fr.get("kind")
        # companions first, the image last (as a camera driver publishes them): a live
        # subscriber pairing by stamp then has the pose and camera_info when the image comes
        writer.write(c["info"], ns, msgs.info(ns, frame_id, d.K, w, h))
        writer.write(c["pose"], ns, msgs.pose(ns, fr["T"]))
        count += 2
        if "detections" in c:
            writer.write(c["detections"], ns, msgs.detections(ns, frame_id, fr["ann"], d.scene, epoch))
            count += 1
        if kind == "unknown_encoding":  # YUYV: a real camera encoding the node does not take
            raw = msgs.image(ns, frame_id, img, "yuv422_yuy2", 2 * w, np.zeros(2 * w * h, np.uint8))
        elif kind == "truncated_data":
            raw = msgs.image(ns, frame_id, img, data=np.ascontiguousarray(img).reshape(-1)[: 3 * w * h // 2])
        else:
            raw = msgs.image(ns, frame_id, img)
        writer.write(c["image"], ns, raw)
        count += 1
    return count


def _ground_truth(d: _Drive, **extra) -> dict[str, Any]:
    scene = d.scene
    return {
        **extra, "config": asdict(d.cfg),
        "topics": {k: {n: t for n, t in v.items() if n != "detections" or d.cfg.detections}
                   for k, v in (("map", MAP_TOPICS), ("live", LIVE_TOPICS))},
        "frame_ids": {"map": MAP_FRAME_ID, "live": LIVE_FRAME_ID, "pose": "map"},
        "statuses": [UNCHANGED, CHANGED, APPEARED, DISAPPEARED],
        "K": d.K.tolist(),
        "keyframes": [{"stamp": _stamp(k["ns"]), "stamp_ns": k["ns"], "T_map_cam": np.round(k["T"], 9).tolist(),
                       "objects": [{"id": int(i), "category": scene.slot(int(i)).categories[0], "box": _box(b),
                                    "status": _STATUS[scene.slot(int(i)).status]}
                                   for i, b in zip(k["ann"].ids, k["ann"].boxes)]}
                      for k in d.keys],
        "frames": [{"stamp": _stamp(f["ns"]), "stamp_ns": f["ns"], "keyframe_stamp_ns": f["key"]["ns"],
                    "T_map_cam": np.round(f["T"], 9).tolist(),
                    "objects": _objects(scene, f["key"]["ann"], f["ann"])} for f in d.lives],
        "bad_frames": [{"stamp_ns": b["ns"], "kind": b["kind"]} for b in d.bad],
    }


def _plugin(storage: str):
    from rosbags.rosbag2 import StoragePlugin

    return StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3


def _nbytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def write_demo_bag(out: str | Path, cfg: Optional[BagConfig] = None,
                   sidecar: Optional[str | Path] = None) -> dict[str, Any]:
    """Both runs in one bag (map run a day before the drive) + the sidecar; returns a summary."""
    from rosbags.rosbag2 import Writer

    cfg = cfg or BagConfig()
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists already; rosbag2 output must be a new folder")
    d = _render(cfg)
    msgs = _Msgs()
    with Writer(out, version=9, storage_plugin=_plugin(cfg.storage)) as writer:
        count = _write_run(writer, msgs, MAP_TOPICS, MAP_FRAME_ID, d.keys, d, 0)
        count += _write_run(writer, msgs, LIVE_TOPICS, LIVE_FRAME_ID, d.lives + d.bad, d, 1)
    side = Path(sidecar) if sidecar else out.with_name(out.name + ".gt.json")
    side.write_text(json.dumps(_ground_truth(d, bag=out.name, storage=cfg.storage), indent=1) + "\n")
    return {"messages": count, "keyframes": len(d.keys), "live_frames": len(d.lives), "bad_frames": len(d.bad),
            "bytes": _nbytes(out), "sidecar": str(side)}


def write_demo_bags(out_dir: str | Path, cfg: Optional[BagConfig] = None,
                    sidecar: Optional[str | Path] = None) -> dict[str, Any]:
    """``out_dir/map`` (keyframes), ``out_dir/drive`` (live frames) and the ground truth; returns a summary."""
    from rosbags.rosbag2 import Writer

    cfg = cfg or BagConfig()
    out = Path(out_dir)
    paths = {"map": out / "map", "drive": out / "drive"}
    for p in paths.values():
        if p.exists():
            raise FileExistsError(f"{p} exists already; rosbag2 output must be a new folder")
    d = _render(cfg)
    msgs = _Msgs()
    out.mkdir(parents=True, exist_ok=True)
    with Writer(paths["map"], version=9, storage_plugin=_plugin(cfg.storage)) as writer:
        n_map = _write_run(writer, msgs, MAP_TOPICS, MAP_FRAME_ID, d.keys, d, 0)
    with Writer(paths["drive"], version=9, storage_plugin=_plugin(cfg.storage)) as writer:
        n_drive = _write_run(writer, msgs, LIVE_TOPICS, LIVE_FRAME_ID, d.lives + d.bad, d, 1)
    side = Path(sidecar) if sidecar else out / GROUND_TRUTH
    side.write_text(json.dumps(_ground_truth(d, bags={"map": "map", "drive": "drive"}, storage=cfg.storage),
                               indent=1) + "\n")
    return {"messages": n_map + n_drive, "map_messages": n_map, "drive_messages": n_drive,
            "keyframes": len(d.keys), "live_frames": len(d.lives), "bad_frames": len(d.bad),
            "bytes": _nbytes(paths["map"]) + _nbytes(paths["drive"]), "sidecar": str(side),
            "map": str(paths["map"]), "drive": str(paths["drive"])}
