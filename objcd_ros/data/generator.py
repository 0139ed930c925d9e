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

import numpy as np
from scipy import ndimage

from ..geometry import fundamental_from_poses, relative_pose
from .camera import PoseOffset, camera_pose, intrinsics, sample_offset
from .categories import CATEGORIES, CATEGORY_IDS
from .render import PlacedScene, RenderResult, place_scene, render_view
from .sample import PairSample
from .scene import ADDED, REMOVED, REPLACED, ChangeShares, Scene, generate_scene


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

    def as_dict(self) -> dict:
        d = asdict(self)
        d["x_range"] = list(self.x_range)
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


def annotate_view(instances: np.ndarray, min_area: int, min_side: int) -> ViewAnnotation:
    """Visible objects of an instance map: ids, boxes from visible pixels, pixel areas."""
    areas = np.bincount(instances.ravel())
    ids, boxes, out_areas = [], [], []
    for i, sl in enumerate(ndimage.find_objects(instances), start=1):
        if sl is None or i >= len(areas) or areas[i] < min_area:
            continue
        ys, xs = sl
        if xs.stop - xs.start < min_side or ys.stop - ys.start < min_side:
            continue
        ids.append(i)
        boxes.append((xs.start, ys.start, xs.stop, ys.stop))
        out_areas.append(int(areas[i]))
    return ViewAnnotation(np.array(ids, dtype=np.int64), np.array(boxes, dtype=np.float32).reshape(-1, 4),
                          np.array(out_areas, dtype=np.int64))


def _id_mask(instances: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Bool mask of the pixels whose instance id is in ``ids`` (a lookup, faster than np.isin)."""
    lut = np.zeros(int(max(instances.max(), ids.max(initial=0))) + 1, dtype=bool)
    lut[ids] = True
    return np.take(lut, instances)


def build_sample(scene: Scene, views: tuple[RenderResult, RenderResult], K: np.ndarray,
                 T0: np.ndarray, T1: np.ndarray, cfg: SynthConfig, pair_id: str, set_id: int,
                 scene_id: str, offset: PoseOffset, ann0: ViewAnnotation | None = None) -> PairSample:
    """Annotate two rendered views of a scene (view 0 at t0, view 1 at t1).

    ``ann0`` may pass view 0's annotation when several pairs share that view.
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
        meta={"pose_offset": offset.as_dict(), "areas0": ann[0].areas, "areas1": ann[1].areas,
              "change0": kinds[0], "change1": kinds[1],
              "lighting": [scene.lighting[0].as_dict(), scene.lighting[1].as_dict()],
              "T_world_cam0": T0, "T_world_cam1": T1})


def generate_location(seed: int, location: int, sets: Sequence[int] = (1, 2, 3, 4),
                      cfg: SynthConfig | None = None) -> list[PairSample]:
    """The pairs of one location for each requested set (scene and reference view shared)."""
    cfg = cfg or SynthConfig()
    rng = _rng(seed, location)
    scene = generate_scene(rng, cfg.x_range, cfg.shares, cfg.density, cfg.town)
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
        out.append(build_sample(scene, (ref, live), K, T0, T1, cfg, pid, s, f"{location:06d}", offset, ref_ann))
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
