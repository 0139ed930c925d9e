"""Synthetic OBJCD pairs: a street scene at two epochs seen from two viewpoints.

Seeding: location ``loc`` of a dataset with seed ``seed`` draws its scene and
reference pose from ``SeedSequence([seed, loc])`` and the target view of set
``s`` from ``SeedSequence([seed, loc, s])``; a pair is therefore the same
whether it is generated alone, with other sets, or in another process.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Iterator, Sequence

import cv2
import numpy as np
from scipy import ndimage

from ..geometry import fundamental_from_poses, relative_pose
from .camera import PoseOffset, camera_pose, intrinsics, sample_offset
from .categories import CATEGORIES, CATEGORY_IDS
from .catalogue import DEFAULT_REUSE, parse_reuse
from .render import NEAR, PlacedScene, RenderResult, place_scene, render_view
from .sample import PairSample
from .scene import ADDED, REMOVED, REPLACED, ChangeShares, Scene, generate_scene

# why an annotated object has no partner in the other view
OUT_OF_VIEW, OCCLUDED, TOO_SMALL, REASON_REMOVED, REASON_ADDED = (
    "out_of_view", "occluded", "too_small", "removed", "added")
REASONS = (OUT_OF_VIEW, OCCLUDED, TOO_SMALL, REASON_REMOVED, REASON_ADDED)


@dataclass
class SynthConfig:
    """Generator settings (all have CARLA-OBJCD-like defaults)."""

    width: int = 512
    height: int = 256
    hfov_deg: float = 90.0
    min_area: int = 40  # visible pixels for an object to be annotated
    min_side: int = 3  # pixels, both box sides
    shares: ChangeShares = field(default_factory=ChangeShares)
    density: float = 1.0
    noise: float = 0.02
    x_range: tuple[float, float] = (1.0, 75.0)
    town: int = 0  # 0: all textures; 1 / 2: disjoint texture halves (train / test "maps")
    reuse: float | str = DEFAULT_REUSE  # catalogue reuse: low / paper / high or a number in [0, 1]
    clutter: bool = True  # trees, hedges, shop-front pillars and awnings (not annotated)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["x_range"] = list(self.x_range)
        d["reuse_level"] = parse_reuse(self.reuse)
        return d


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(k) for k in key]))


def reference_pose(scene: Scene, rng: np.random.Generator) -> np.ndarray:
    """A drive-recorder pose on the road (right half), looking along the street."""
    r = scene.layout.road_half
    return camera_pose(0.0, -rng.uniform(0.2, 0.85) * r, rng.uniform(1.3, 1.8),
                       roll=math.radians(rng.normal(0, 0.7)), pitch=math.radians(rng.normal(0, 1.5)),
                       yaw=math.radians(rng.normal(0, 2.0)))


@dataclass
class ViewAnnotation:
    ids: np.ndarray
    boxes: np.ndarray
    areas: np.ndarray
    # visible but below the annotation threshold: ignore regions
    ignore_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    ignore_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))
    ignore_areas: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def annotate_view(instances: np.ndarray, min_area: int, min_side: int) -> ViewAnnotation:
    """Visible objects of an instance map: ids, boxes from visible pixels, pixel areas.

    Objects with visible pixels below ``min_area`` or ``min_side`` go to the
    ignore lists (same box convention).
    """
    areas = np.bincount(instances.ravel())
    out: tuple[list, ...] = ([], [], [], [], [], [])
    for i, sl in enumerate(ndimage.find_objects(instances), start=1):
        if sl is None or i >= len(areas) or areas[i] == 0:
            continue
        ys, xs = sl
        small = areas[i] < min_area or xs.stop - xs.start < min_side or ys.stop - ys.start < min_side
        k = 3 if small else 0
        out[k].append(i)
        out[k + 1].append((xs.start, ys.start, xs.stop, ys.stop))
        out[k + 2].append(int(areas[i]))
    ids, boxes, ar, iids, iboxes, iar = out
    return ViewAnnotation(np.array(ids, dtype=np.int64), np.array(boxes, dtype=np.float32).reshape(-1, 4),
                          np.array(ar, dtype=np.int64), np.array(iids, dtype=np.int64),
                          np.array(iboxes, dtype=np.float32).reshape(-1, 4), np.array(iar, dtype=np.int64))


def projected_area(placed: PlacedScene, instance_id: int, epoch: int, K: np.ndarray, T_world_cam: np.ndarray,
                   size: tuple[int, int]) -> tuple[int, int, bool, float]:
    """(pixels inside the image, pixels in total, in front of the camera, smaller side of
    the in-image box) of an object's unoccluded silhouette (union of its primitives'
    projected hulls) at ``epoch``."""
    pa = placed.arrays
    sel = np.flatnonzero((placed.instance == instance_id) & placed.present[epoch])
    if len(sel) == 0:
        return 0, 0, False, 0.0
    W, H = size
    R_cw = T_world_cam[:3, :3].T
    C = T_world_cam[:3, 3]
    hulls = []
    for k in sel:
        V = (pa.verts[pa.prim_vert_start[k]:pa.prim_vert_start[k + 1]] - C) @ R_cw.T
        if V[:, 2].min() < NEAR:  # straddles or behind the camera plane: not in view
            return 0, 0, False, 0.0
        uv = V[:, :2] / V[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        hulls.append(cv2.convexHull(np.clip(uv, -4 * W, 5 * W).astype(np.float32)))
    pts = np.concatenate(hulls)[:, 0]
    lo = np.floor(pts.min(axis=0)).astype(int)
    hi = np.ceil(pts.max(axis=0)).astype(int) + 1
    ext = hi - lo
    scale = max(1.0, float(max(ext)) / 1024.0)  # huge silhouettes: count on a coarser grid
    shape = (int(math.ceil(ext[1] / scale)) + 1, int(math.ceil(ext[0] / scale)) + 1)
    mask = np.zeros(shape, np.uint8)
    for h in hulls:
        cv2.fillConvexPoly(mask, np.round((h[:, 0] - lo) / scale * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    total = int(mask.sum() * scale * scale)
    x0, y0 = (np.array([0, 0]) - lo) / scale
    x1, y1 = (np.array([W, H]) - lo) / scale
    inner = mask[max(int(y0), 0):max(int(y1), 0), max(int(x0), 0):max(int(x1), 0)]
    side = 0.0
    if inner.any():
        rows, cols = np.flatnonzero(inner.any(axis=1)), np.flatnonzero(inner.any(axis=0))
        side = (min(rows[-1] - rows[0], cols[-1] - cols[0]) + 1) * scale
    return int(inner.sum() * scale * scale), total, True, float(side)


def unmatched_reason(scene: Scene, placed: PlacedScene, instance_id: int, view: int, K: np.ndarray,
                     T_other: np.ndarray, size: tuple[int, int], cfg: "SynthConfig") -> str:
    """Why the object ``instance_id`` annotated in ``view`` is not annotated in the other view.

    ``removed`` / ``added``: it does not exist at the other epoch; otherwise its
    unoccluded silhouette in the other view decides: nothing of it inside the
    image (or it straddles the camera plane), or cut by the border to below the
    annotation threshold: ``out_of_view``; too few pixels even unoccluded:
    ``too_small``; else ``occluded``.
    """
    other = 1 - view
    if scene.slot(instance_id).categories[other] is None:
        return REASON_REMOVED if view == 0 else REASON_ADDED
    inside, total, front, side = projected_area(placed, instance_id, other, K, T_other, size)
    if not front or inside == 0:
        return OUT_OF_VIEW
    if inside < cfg.min_area:
        return OUT_OF_VIEW if total >= cfg.min_area else TOO_SMALL
    if side < cfg.min_side:
        return TOO_SMALL
    return OCCLUDED


def _id_mask(instances: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Bool mask of the pixels whose instance id is in ``ids`` (a lookup, faster than np.isin)."""
    lut = np.zeros(int(max(instances.max(), ids.max(initial=0))) + 1, dtype=bool)
    lut[ids] = True
    return np.take(lut, instances)


def build_sample(scene: Scene, views: tuple[RenderResult, RenderResult], K: np.ndarray,
                 T0: np.ndarray, T1: np.ndarray, cfg: SynthConfig, pair_id: str, set_id: int,
                 scene_id: str, offset: PoseOffset, ann0: ViewAnnotation | None = None,
                 placed: PlacedScene | None = None) -> PairSample:
    """Annotate two rendered views of a scene (view 0 at t0, view 1 at t1).

    ``ann0`` may pass view 0's annotation when several pairs share that view;
    ``placed`` the scene's placed primitives (for the unmatched reasons).
    """
    ann = [ann0 or annotate_view(views[0].instances, cfg.min_area, cfg.min_side),
           annotate_view(views[1].instances, cfg.min_area, cfg.min_side)]
    changed_status = ({REMOVED, REPLACED}, {ADDED, REPLACED})
    labels, changed, kinds = [], [], []
    for epoch, a in enumerate(ann):
        slots = [scene.slot(int(i)) for i in a.ids]
        labels.append(np.array([CATEGORY_IDS[s.categories[epoch]] for s in slots], dtype=np.int64))
        changed.append(np.array([s.status in changed_status[epoch] for s in slots], dtype=bool))
        kinds.append([s.status for s in slots])
    pos1 = {int(i): j for j, i in enumerate(ann[1].ids)}
    matches = np.array([(i, pos1[int(k)]) for i, k in enumerate(ann[0].ids) if int(k) in pos1],
                       dtype=np.int64).reshape(-1, 2)
    masks = [_id_mask(v.instances, a.ids[c]) for v, a, c in zip(views, ann, changed)]
    placed = placed or place_scene(scene)
    size = (cfg.width, cfg.height)
    matched = [set(matches[:, 0].tolist()), set(matches[:, 1].tolist())]
    poses = (T0, T1)
    reasons = [tuple("" if i in matched[v] else
                     unmatched_reason(scene, placed, int(k), v, K, poses[1 - v], size, cfg)
                     for i, k in enumerate(a.ids)) for v, a in enumerate(ann)]
    T_0to1 = relative_pose(T0, T1)
    F = fundamental_from_poses(K, K, T_0to1)
    return PairSample(
        pair_id=pair_id, image0=views[0].image, image1=views[1].image,
        boxes0=ann[0].boxes, boxes1=ann[1].boxes, labels0=labels[0], labels1=labels[1],
        changed0=changed[0], changed1=changed[1], matches=matches, K0=K.copy(), K1=K.copy(),
        T_0to1=T_0to1, F=F, ids0=ann[0].ids, ids1=ann[1].ids,
        instances0=views[0].instances, instances1=views[1].instances,
        change_mask0=masks[0], change_mask1=masks[1], depth0=views[0].depth, depth1=views[1].depth,
        set_id=set_id, scene_id=scene_id, categories=CATEGORIES,
        reasons0=reasons[0], reasons1=reasons[1], ignore0=ann[0].ignore_boxes, ignore1=ann[1].ignore_boxes,
        ignore_ids0=ann[0].ignore_ids, ignore_ids1=ann[1].ignore_ids,
        meta={"pose_offset": offset.as_dict(), "areas0": ann[0].areas, "areas1": ann[1].areas,
              "change0": kinds[0], "change1": kinds[1],
              "ignore_areas0": ann[0].ignore_areas, "ignore_areas1": ann[1].ignore_areas,
              "lighting": [scene.lighting[0].as_dict(), scene.lighting[1].as_dict()],
              "T_world_cam0": T0, "T_world_cam1": T1})


def generate_location(seed: int, location: int, sets: Sequence[int] = (1, 2, 3, 4),
                      cfg: SynthConfig | None = None) -> list[PairSample]:
    """The pairs of one location for each requested set (scene and reference view shared)."""
    cfg = cfg or SynthConfig()
    rng = _rng(seed, location)
    scene = generate_scene(rng, cfg.x_range, cfg.shares, cfg.density, cfg.town, cfg.reuse, seed, cfg.clutter)
    T0 = reference_pose(scene, rng)
    K = intrinsics(cfg.width, cfg.height, cfg.hfov_deg)
    size = (cfg.width, cfg.height)
    placed: PlacedScene = place_scene(scene)
    ref = render_view(scene, 0, K, T0, size, _rng(seed, location, 0, 0), cfg.noise, placed)
    ref_ann = annotate_view(ref.instances, cfg.min_area, cfg.min_side)
    out = []
    for s in sets:
        srng = _rng(seed, location, s)
        offset = sample_offset(s, srng)
        T1 = offset.apply(T0)
        live = render_view(scene, 1, K, T1, size, _rng(seed, location, s, 1), cfg.noise, placed)
        pid = f"{location:06d}_s{s}"
        out.append(build_sample(scene, (ref, live), K, T0, T1, cfg, pid, s, f"{location:06d}", offset, ref_ann,
                                placed))
    return out


def generate_pair(seed: int, location: int, set_id: int, cfg: SynthConfig | None = None) -> PairSample:
    """One pair (location ``location``, viewpoint set ``set_id``) in memory."""
    return generate_location(seed, location, (set_id,), cfg)[0]


def generate_pairs(seed: int, pairs: int, sets: Sequence[int] = (1, 2, 3, 4),
                   cfg: SynthConfig | None = None, start: int = 0) -> Iterator[PairSample]:
    """``pairs`` samples: consecutive groups of ``len(sets)`` pairs share a location."""
    n_loc = -(-pairs // len(sets))
    done = 0
    for loc in range(start, start + n_loc):
        want = sets[: min(len(sets), pairs - done)]
        for sample in generate_location(seed, loc, want, cfg):
            yield sample
            done += 1
