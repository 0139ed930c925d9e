"""Exact 3D ground truth of a synth-bag street: object geometry and per-view visibility.

The street is rendered from known 3D primitives, so every object's extent in the
map frame (the frame of the bag's poses) is exact, and so is whether a camera
could see it. Object ids are the scene's instance ids: the same physical object
has the same id in every keyframe, every drive frame and every drive.

Visibility of an object in one view (thresholds: the bag's annotation thresholds,
``min_area`` visible pixels and ``min_side`` pixels on both box sides):

- ``visible``: at least ``min_area`` of its pixels are visible in the rendered
  instance map and its box is at least ``min_side`` wide and high (exactly the
  objects that get a ground-truth box);
- ``out_of_view``: no part of its unoccluded silhouette is inside the image, or
  part of it is behind the camera plane, or the image border cuts it below the
  thresholds (while the whole silhouette would pass them);
- ``too_small``: even unoccluded and uncut it has fewer than ``min_area`` pixels
  or a side under ``min_side`` pixels;
- ``occluded``: it would pass the thresholds unoccluded, but nearer surfaces
  (other objects, trees, buildings) leave less than that visible.

"Unoccluded" is the object rasterised alone with the renderer's own pixel rule
(pixel centres), so the four states follow exactly from the rendered images.

An object absent at the view's epoch (a DISAPPEARED object in a drive frame, an
APPEARED one in a keyframe) gets the visibility of its *place*: its geometry of
the other epoch, rasterised against the rendered depth, so "visible" means the
camera would have seen it had it been there (a drive that sees the place of a
DISAPPEARED object can tell it is gone).
"""
from __future__ import annotations

from typing import Any, Iterable, Optional

import numpy as np

from .categories import APPEARED, CHANGED, DISAPPEARED, UNCHANGED
from .render import F32, NEAR, PlacedScene
from .scene import ADDED, REMOVED, REPLACED, Scene

VISIBLE, OUT_OF_VIEW, OCCLUDED, TOO_SMALL = "visible", "out_of_view", "occluded", "too_small"
VISIBILITY = (VISIBLE, OUT_OF_VIEW, OCCLUDED, TOO_SMALL)
STATUS_OF = {ADDED: APPEARED, REMOVED: DISAPPEARED, REPLACED: CHANGED, "unchanged": UNCHANGED}


def _r(v: Iterable[float], nd: int = 3) -> list[float]:
    return [round(float(x), nd) for x in v]


class SceneTruth:
    """Per-object geometry and per-view visibility of one placed scene."""

    def __init__(self, scene: Scene, placed: PlacedScene) -> None:
        self.scene, self.placed = scene, placed
        pa = placed.arrays
        self._vstart = pa.prim_vert_start
        # primitive indices of each instance at each epoch
        self._prims: list[dict[int, np.ndarray]] = []
        for e in (0, 1):
            sel = np.flatnonzero((placed.instance > 0) & placed.present[e])
            inst = placed.instance[sel]
            order = np.argsort(inst, kind="stable")
            sel, inst = sel[order], inst[order]
            cuts = np.flatnonzero(np.diff(inst)) + 1
            self._prims.append({int(g[0]): s for g, s in zip(np.split(inst, cuts), np.split(sel, cuts)) if len(g)})
        # vertex indices of each instance at each epoch
        s = self._vstart
        self._placed_obj: dict[tuple[int, int], Any] = {}  # absent objects' own primitives, placed once
        self._vidx = [{i: np.concatenate([np.arange(s[k], s[k + 1]) for k in p]) for i, p in d.items()}
                      for d in self._prims]

    def _verts(self, iid: int, epoch: int) -> np.ndarray:
        return self.placed.arrays.verts[self._vidx[epoch][iid]]

    def _epoch_of(self, iid: int, epoch: int) -> Optional[int]:
        """The epoch whose geometry stands for object ``iid`` in a view at ``epoch`` (None: no geometry)."""
        for e in (epoch, 1 - epoch):
            if iid in self._prims[e]:
                return e
        return None

    def objects(self) -> list[dict[str, Any]]:
        """Every object: id, status, categories, centre and size (axis-aligned box, map frame, m) per epoch.

        ``position`` / ``size`` are the map epoch's (the drive epoch's for an APPEARED object)."""
        out = []
        for slot in self.scene.slots:
            iid = slot.instance_id
            geo: dict[str, Optional[dict[str, list[float]]]] = {}
            for e, name in ((0, "map"), (1, "drive")):
                if iid not in self._prims[e]:
                    geo[name] = None
                    continue
                V = self._verts(iid, e)
                lo, hi = V.min(axis=0), V.max(axis=0)
                geo[name] = {"position": _r((lo + hi) / 2), "size": _r(hi - lo)}
            main = geo["map"] or geo["drive"] or {"position": None, "size": None}
            out.append({"id": iid, "status": STATUS_OF[slot.status], "category_map": slot.categories[0],
                        "category_drive": slot.categories[1], "position": main["position"], "size": main["size"],
                        "geometry": geo})
        return out

    def visibility(self, epoch: int, K: np.ndarray, T_world_cam: np.ndarray, size: tuple[int, int],
                   visible_ids: Iterable[int], depth: np.ndarray, min_area: int, min_side: int) -> dict[str, list[int]]:
        """Every object's visibility in one view at ``epoch``: {state: sorted ids} (module docstring).

        ``visible_ids`` are the objects annotated in the rendered view, ``depth`` its depth map."""
        vis = {int(i) for i in visible_ids}
        out: dict[str, list[int]] = {k: [] for k in VISIBILITY}
        view = _View(K, T_world_cam, size, depth, min_area, min_side)
        Vc = (self.placed.arrays.verts - view.C) @ view.R_cw.T  # every vertex in the camera frame
        with np.errstate(divide="ignore", invalid="ignore"):
            px = K[0, 0] * Vc[:, 0] / Vc[:, 2] + K[0, 2]
            py = K[1, 1] * Vc[:, 1] / Vc[:, 2] + K[1, 2]
        W, H = size
        for slot in self.scene.slots:
            iid = slot.instance_id
            e = self._epoch_of(iid, epoch)
            if iid in vis:
                state = VISIBLE
            elif e is None or Vc[self._vidx[e][iid], 2].min() < NEAR:  # behind or straddling the camera plane
                state = OUT_OF_VIEW
            else:
                v = self._vidx[e][iid]
                x0, x1, y0, y1 = px[v].min(), px[v].max(), py[v].min(), py[v].max()
                if x1 < 0 or x0 >= W or y1 < 0 or y0 >= H:
                    state = OUT_OF_VIEW  # the silhouette's box misses the image
                elif (x1 - x0 + 2) * (y1 - y0 + 2) < min_area:
                    state = TOO_SMALL  # even its whole box has fewer pixels than min_area
                else:
                    state = self._reason(iid, e, epoch, view, (x0, y0, x1, y1))
            out[state].append(iid)
        return out

    def _reason(self, iid: int, e: int, epoch: int, view: "_View", box: tuple[float, ...]) -> str:
        """Visibility of an object not annotated in the view (or absent at ``epoch``: of its place),
        from its own rasterisation (the renderer's pixel rule) in the image and, when cut by the
        border, beyond it."""
        W, H = view.size
        x0, y0, x1, y1 = (int(np.floor(box[0])), int(np.floor(box[1])), int(np.ceil(box[2])) + 1,
                          int(np.ceil(box[3])) + 1)
        inner = (max(0, x0), max(0, y0), min(W, x1), min(H, y1))
        zinv = self._raster(iid, e, view, inner)
        if not _passes(zinv > 0, view):
            if inner == (x0, y0, x1, y1):
                return TOO_SMALL
            if (x1 - x0) * (y1 - y0) > 4 * W * H:  # huge beyond the border: cut, not small
                return OUT_OF_VIEW
            return OUT_OF_VIEW if _passes(self._raster(iid, e, view, (x0, y0, x1, y1)) > 0, view) else TOO_SMALL
        if e == epoch:  # present, large enough unoccluded, yet not annotated
            return OCCLUDED
        d = view.depth[inner[1]:inner[3], inner[0]:inner[2]]
        with np.errstate(divide="ignore"):
            scene_zinv = np.where(d > 0, F32(1) / d, F32(0))
        return VISIBLE if _passes((zinv > 0) & (zinv > scene_zinv * F32(1.0001)), view) else OCCLUDED

    def _raster(self, iid: int, e: int, view: "_View", win: tuple[int, int, int, int]) -> np.ndarray:
        """Inverse depth of object ``iid`` (geometry of epoch ``e``) alone, in pixel window ``win``
        (the renderer's plane test per pixel centre: ``render._rasterize_prims`` for one object)."""
        from .shapes import place

        x0, y0, x1, y1 = win
        key = (iid, e)
        if key not in self._placed_obj:
            self._placed_obj[key] = place(self.scene.slot(iid).prims[e])
        pa = self._placed_obj[key]
        K = view.K
        rx = ((np.arange(x0, x1) + 0.5 - K[0, 2]) / K[0, 0]).astype(F32)
        ry = ((np.arange(y0, y1) + 0.5 - K[1, 2]) / K[1, 1]).astype(F32)
        n_c = pa.planes[:, :3] @ view.R_cw.T
        c_c = pa.planes[:, 3] - pa.planes[:, :3] @ view.C
        with np.errstate(divide="ignore", invalid="ignore"):
            coef = (n_c / c_c[:, None]).astype(F32)  # w = a x + b y + e per plane
        zinv = np.zeros((y1 - y0, x1 - x0), F32)
        for k in range(len(pa.prim_plane_start) - 1):
            sl = slice(pa.prim_plane_start[k], pa.prim_plane_start[k + 1])
            front = c_c[sl] < 0
            if not front.any():  # the camera is inside the primitive
                continue
            w = coef[sl, 0, None, None] * rx + (coef[sl, 1, None] * ry + coef[sl, 2, None])[:, :, None]
            w_in = w[front].min(axis=0)
            cover = (w_in > 0) & (w_in < F32(1.0 / NEAR))
            if not front.all():
                cover &= w_in >= w[~front].max(axis=0)
            np.maximum(zinv, np.where(cover, w_in, F32(0)), out=zinv)
        return zinv


def _passes(mask: np.ndarray, view: "_View") -> bool:
    """The annotation rule (``annotate_view``): enough pixels and a box at least min_side each way."""
    if int(mask.sum()) < view.min_area:
        return False
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return min(rows[-1] - rows[0], cols[-1] - cols[0]) + 1 >= view.min_side


class _View:
    """One camera view: K, pose, image size, depth map, thresholds."""

    def __init__(self, K: np.ndarray, T: np.ndarray, size: tuple[int, int], depth: np.ndarray, min_area: int,
                 min_side: int) -> None:
        self.K, self.T, self.size, self.depth = K, T, size, depth
        self.min_area, self.min_side = min_area, min_side
        self.R_cw, self.C = T[:3, :3].T, T[:3, 3]


# ----------------------------------------------------------------------------- readers
def drives(gt: dict[str, Any]) -> list[dict[str, Any]]:
    """The drives of a ground truth (one entry for files written before ``drives`` existed)."""
    if gt.get("drives"):
        return gt["drives"]
    return [{"name": "drive", "frames": gt.get("frames", []), "bad_frames": gt.get("bad_frames", [])}]


def for_stamps(gt: dict[str, Any], stamps: Iterable[int]) -> dict[str, Any]:
    """``gt`` with ``frames`` / ``bad_frames`` of the drive that holds most of ``stamps`` (drive frame
    stamps, e.g. of a change report): a report of drive 2 is scored against drive 2's frames."""
    ds = drives(gt)
    if len(ds) < 2:
        return gt
    want = set(int(s) for s in stamps)
    best = max(ds, key=lambda d: len(want & {int(f["stamp_ns"]) for f in d["frames"]}))
    return {**gt, "frames": best["frames"], "bad_frames": best.get("bad_frames", [])}
