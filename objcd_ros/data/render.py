"""A z-buffered CPU ray-caster/rasterizer for street scenes (numpy + OpenCV).

Per view it produces a BGR image, a per-pixel instance-id map and a depth map.
The street "stuff" (road, curbs, sidewalks, facades) is intersected analytically
per pixel; every "thing" primitive is a convex polytope whose front surface is
found per pixel inside its screen box from its planes: with
``w_i = (n_i . r) / c_i`` (affine in the pixel, camera-frame planes
``n_i . X <= c_i``), the inverse depth of the ray's entry point is the minimum
over front-facing planes, and the pixel is covered when that is >= the maximum
over back-facing planes. Stuff and things meet in one inverse-depth z-buffer;
shading (texture, Lambert sun + ambient, building and object shadows, white
balance, haze, sensor noise) is deferred to one pass over the visible pixels.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from .scene import Layout, Lighting, Scene
from .shapes import PlacedArrays, place
from .textures import TILE, texture_bank

NEAR = 0.2  # metres
SHADOW_RANGE_M = 70.0  # objects farther away cast no (few-pixel) shadows
N_GROUND = 5  # stuff faces 0..4: road, sidewalk L/R, curb L/R; facades follow
F32 = np.float32


@dataclass
class RenderResult:
    image: np.ndarray  # (H, W, 3) uint8 BGR
    instances: np.ndarray  # (H, W) int32, 0 = stuff / sky
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 = sky


@dataclass
class _Faces:
    uv: np.ndarray  # (F, 2, 4) float32: u, v = A . X + b
    tex: np.ndarray  # (F,) int
    tint: np.ndarray  # (F, 3) float32 RGB
    repeat: np.ndarray  # (F,) bool
    normal: np.ndarray  # (F, 3)
    instance: np.ndarray  # (F,) int32


@dataclass
class PlacedScene:
    """The primitives of both epochs placed once (shared by all views of a scene)."""

    arrays: PlacedArrays
    instance: np.ndarray  # (N,) instance id per primitive
    present: np.ndarray  # (2, N) bool: primitive exists at epoch 0 / 1
    faces: "_Faces | None" = None  # face table of stuff + primitives, built on first use
    n_stuff: int = 0


def place_scene(scene: Scene) -> PlacedScene:
    """Place every primitive of both epochs once (unchanged objects share theirs)."""
    prims, inst, seen = [], [], {}
    pres: list[list[bool]] = []
    for epoch in (0, 1):
        for s in scene.slots:
            for p in s.prims[epoch]:
                k = seen.get(id(p))
                if k is None:
                    k = seen[id(p)] = len(prims)
                    prims.append(p)
                    inst.append(s.instance_id)
                    pres.append([False, False])
                pres[k][epoch] = True
    for p in scene.clutter:  # trees, hedges, facade parts: instance 0 (not annotated), both epochs
        prims.append(p)
        inst.append(0)
        pres.append([True, True])
    present = np.array(pres, dtype=bool).reshape(-1, 2).T
    return PlacedScene(place(prims), np.array(inst, dtype=np.int32), present)


_STUFF_CACHE: dict = {}  # one entry: the last pose's stuff layer (the layout is kept alive with it)


@lru_cache(maxsize=1)
def _noise_bank() -> np.ndarray:
    """A fixed 1024x1024 N(0, 1) field; views take random crops (cheap sensor noise)."""
    return np.random.default_rng(7).standard_normal((1024, 1024)).astype(F32)


@lru_cache(maxsize=1)
def _bank_bgr_flat() -> np.ndarray:
    bank, _ = texture_bank()
    return np.ascontiguousarray(bank[..., ::-1]).reshape(-1, 3)


def _stuff_faces(layout: Layout) -> _Faces:
    """Face table of the stuff (world-aligned texture maps)."""
    uv, tex, tint, nrm = [], [], [], []

    def add(mat, A_u, A_v, n):
        uv.append(np.array([[*A_u, 0.0], [*A_v, 0.0]]) / mat.tile_m)
        tex.append(mat.tex)
        tint.append(mat.tint)
        nrm.append(n)

    up = (0.0, 0.0, 1.0)
    add(layout.road_mat, (1, 0, 0), (0, 1, 0), up)
    add(layout.sidewalk_mats[0], (1, 0, 0), (0, 1, 0), up)
    add(layout.sidewalk_mats[1], (1, 0, 0), (0, 1, 0), up)
    add(layout.curb_mat, (1, 0, 0), (0, 0, -1), (0.0, -1.0, 0.0))  # left curb faces -y
    add(layout.curb_mat, (1, 0, 0), (0, 0, -1), (0.0, 1.0, 0.0))
    for side, b in zip((1, -1), layout.buildings):
        for m in b.materials:
            add(m, (1, 0, 0), (0, 0, -1), (0.0, -float(side), 0.0))
    n = len(tex)
    return _Faces(np.array(uv, F32), np.array(tex), np.array(tint, F32), np.ones(n, bool),
                  np.array(nrm), np.zeros(n, dtype=np.int32))


def _merge(stuff: _Faces, pa: PlacedArrays, plane_instance: np.ndarray) -> _Faces:
    return _Faces(np.concatenate([stuff.uv, pa.uv]), np.concatenate([stuff.tex, pa.tex]),
                  np.concatenate([stuff.tint, pa.tint]), np.concatenate([stuff.repeat, pa.repeat]),
                  np.concatenate([stuff.normal, pa.planes[:, :3]]),
                  np.concatenate([stuff.instance, plane_instance.astype(np.int32)]))


def _stuff_layer(layout: Layout, C: tuple[float, float, float], d: tuple[np.ndarray, ...]):
    """Inverse depth (0 where none) and face id (-1 = sky) of the street stuff per pixel.

    Every stuff surface is planar, so its inverse depth along a ray ``d`` (with
    d_z = 1 in the camera frame) is linear in ``d``; the in-surface tests are
    written multiplied through by it, which avoids most divisions.
    """
    dx, dy, dz = d
    r, h, yb = layout.road_half, layout.curb_h, layout.facade_y
    cx, cy, cz = C
    # road z = 0: w = -dz / cz; |y| <= r  <=>  |cy w + dy| <= r w
    w_road = dz * F32(-1.0 / cz)
    ok = (np.abs(dy - dz * F32(cy / cz)) <= w_road * F32(r)) & (w_road > 0)
    w = np.where(ok, w_road, F32(0))
    # sidewalks z = h (camera above them): |y| > r
    w_walk = dz * F32(-1.0 / (cz - h))
    yw = dy - dz * F32(cy / (cz - h))  # y * w
    ok = (np.abs(yw) > w_walk * F32(r)) & (w_walk > w)
    w = np.where(ok, w_walk, w)
    i32 = np.int32
    fid = np.where(ok, np.where(yw > 0, i32(1), i32(2)), i32(0))
    is_left = dy >= 0
    # curbs y = +-r, between z = 0 and h
    w_curb = dy * np.where(is_left, F32(1.0 / (r - cy)), F32(-1.0 / (r + cy)))
    zc = dz + w_curb * F32(cz)  # z * w
    ok = (zc >= 0) & (zc <= w_curb * F32(h)) & (w_curb > w)
    w = np.where(ok, w_curb, w)
    fid = np.where(ok, np.where(is_left, i32(3), i32(4)), fid)
    # facades y = +-yb, from z = h up to the building's height
    w_fac = dy * np.where(is_left, F32(1.0 / (yb - cy)), F32(-1.0 / (yb + cy)))
    cand = w_fac > w
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(cand, F32(1) / w_fac, F32(0))
    x_fac = F32(cx) + dx * inv
    z_fac = F32(cz) + dz * inv
    face = layout.facade_faces(x_fac, is_left)  # N_GROUND-relative facade face ids
    height = np.take(layout.facade_heights, face)
    ok = cand & (z_fac >= h) & (z_fac < height)
    w = np.where(ok, w_fac, w)
    fid = np.where(ok, face + i32(N_GROUND), fid)
    fid[w <= 0] = -1
    return w, fid


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (n, 3) to z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _object_shadows(pa: PlacedArrays, present: np.ndarray, light: Lighting, K: np.ndarray,
                    R_cw: np.ndarray, C: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """uint8 mask of the primitives' cast shadows on their ground plane, in the image."""
    H, W = shape
    mask = np.zeros((H, W), np.uint8)
    s = light.sun_dir
    if not light.shadows or s[2] <= 0.05 or len(pa.verts) == 0:
        return mask
    V = pa.verts
    starts = pa.prim_vert_start
    ground = np.minimum.reduceat(V[:, 2], starts[:-1])  # each primitive's lowest point
    base = np.repeat(ground, np.diff(starts))
    G = V - ((V[:, 2] - base) / s[2])[:, None] * s[None, :]  # along the sun ray to the base plane
    Gc = (G - C) @ R_cw.T
    zc = Gc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        px = K[0, 0] * Gc[:, 0] / zc + K[0, 2]
        py = K[1, 1] * Gc[:, 1] / zc + K[1, 2]
    zmin = np.minimum.reduceat(zc, starts[:-1])
    zmax = np.maximum.reduceat(zc, starts[:-1])
    x0, x1 = np.minimum.reduceat(px, starts[:-1]), np.maximum.reduceat(px, starts[:-1])
    y0, y1 = np.minimum.reduceat(py, starts[:-1]), np.maximum.reduceat(py, starts[:-1])
    inside = (x1 >= 0) & (x0 < W) & (y1 >= 0) & (y0 < H) & ((x1 - x0) * (y1 - y0) >= 1.0)  # >= ~1 px
    todo = np.flatnonzero(present & (zmax >= NEAR) & (zmin < SHADOW_RANGE_M) & ((zmin < NEAR) | inside))
    pts = np.stack([px, py], axis=1)
    for k in todo:
        a, b = starts[k], starts[k + 1]
        if zmin[k] >= NEAR:
            hull = cv2.convexHull(np.round(pts[a:b] * 16).astype(np.int32))
        else:
            order = cv2.convexHull(G[a:b, :2].astype(np.float32), returnPoints=False)[:, 0]
            poly = _clip_near(Gc[a:b][order], NEAR)
            if len(poly) < 3:
                continue
            uv = (poly[:, :2] / poly[:, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            hull = np.round(np.clip(uv, -8 * W, 8 * W) * 16).astype(np.int32)
        cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask


def _building_shadow(layout: Layout, light: Lighting, P: tuple[np.ndarray, ...]) -> np.ndarray:
    """Per point: shadowed by the facades of the street side the sun shines over."""
    s = light.sun_dir
    if not light.shadows or abs(s[1]) < 1e-3 or s[2] <= 0:
        return np.zeros(P[0].shape, bool)
    side = 1 if s[1] > 0 else -1
    b = layout.buildings[0 if side > 0 else 1]
    k = (F32(side * layout.facade_y) - P[1]) * F32(1.0 / s[1])
    x = P[0] + k * F32(s[0])
    z = P[2] + k * F32(s[2])
    return (k > 0) & (z < b.heights[b.index(x)]) & (np.abs(P[1]) < F32(layout.facade_y - 1e-3))


def _road_markings(layout: Layout, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bool per road point: painted (lane lines, edge lines, crosswalks)."""
    r = layout.road_half
    lane_w = 2 * r / layout.lanes
    ay = np.abs(y)
    paint = np.abs(ay - F32(r - 0.3)) < 0.08
    xq = x * F32(1 / 9.0)
    dash = (xq - np.floor(xq)) < F32(1 / 3.0)
    for k in range(1, layout.lanes):
        yl = -r + k * lane_w
        m = np.abs(y - F32(yl)) < 0.08
        paint |= m if abs(yl) < 0.1 else (m & dash)
    for xc in layout.crosswalks:
        paint |= (np.abs(x - F32(xc)) < 2.0) & ((y - np.floor(y)) < 0.5)
    return paint


_SMALL = 16  # primitives whose screen box fits 16x16 px are rasterized together


def _rasterize_small(sel, xa_, ya_, bw, bh, pstart, nfront, nplanes, coef, face_of, rx, ry, zinv, fid,
                     zinv_max) -> None:
    """Batched version of the per-primitive loop for primitives with small screen boxes.

    Groups share a plane count and a padded box size, so nothing is padded much.
    """
    H, W = zinv.shape
    size = np.maximum(bw[sel], bh[sel])
    bucket = np.where(size <= 4, 4, np.where(size <= 8, 8, _SMALL))
    pix_all, w_all, face_all = [], [], []
    for key in np.unique(nplanes[sel] * 100 + bucket):
        g = sel[(nplanes[sel] * 100 + bucket) == key]
        npl, S = int(key // 100), int(key % 100)
        k = np.arange(npl)
        p0, nf = pstart[g], nfront[g]
        pidx = p0[:, None] + k[None, :]  # (n, npl)
        is_front = k[None, :] < nf[:, None]
        X = xa_[g].astype(np.int64)[:, None] + np.arange(S)[None, :]
        Y = ya_[g].astype(np.int64)[:, None] + np.arange(S)[None, :]
        inside = (X < W)[:, None, :] & (Y < H)[:, :, None]  # (n, S, S)
        X, Y = np.minimum(X, W - 1), np.minimum(Y, H - 1)
        cf = coef[pidx]  # (n, npl, 3)
        w = cf[:, :, 0, None, None] * rx[X][:, None, None, :] + (cf[:, :, 1, None] * ry[Y][:, None, :]
                                                                + cf[:, :, 2, None])[..., None]
        fm = is_front[:, :, None, None]
        wf = np.where(fm, w, F32(np.inf))
        arg = wf.argmin(axis=1)
        w_in = np.take_along_axis(wf, arg[:, None], axis=1)[:, 0]
        cover = inside & (w_in < zinv_max) & (w_in > 0)
        if (nf < npl).any():
            cover &= w_in >= np.where(fm, F32(-np.inf), w).max(axis=1)
        ii, yy, xx = np.nonzero(cover)
        pix_all.append(Y[ii, yy] * W + X[ii, xx])
        w_all.append(w_in[ii, yy, xx])
        face_all.append(face_of[pidx[ii, arg[ii, yy, xx]]])
    pix, wv, face = np.concatenate(pix_all), np.concatenate(w_all), np.concatenate(face_all)
    if len(pix) == 0:
        return
    o = np.lexsort((-wv, pix))  # per pixel, nearest fragment first
    pix, wv, face = pix[o], wv[o], face[o]
    first = np.r_[True, pix[1:] != pix[:-1]]
    pix, wv, face = pix[first], wv[first], face[first]
    zf, ff = zinv.reshape(-1), fid.reshape(-1)
    win = wv > zf[pix]
    zf[pix[win]] = wv[win]
    ff[pix[win]] = face[win]


def _rasterize_prims(pa: PlacedArrays, K, R_cw, C, rx, ry, zinv, fid, n_stuff, size,
                     present: np.ndarray | None = None) -> None:
    """Z-buffer every (present) primitive into (zinv, fid), in place."""
    W, H = size
    Vc = (pa.verts - C) @ R_cw.T
    starts = pa.prim_vert_start[:-1]
    zmin = np.minimum.reduceat(Vc[:, 2], starts)
    zmax = np.maximum.reduceat(Vc[:, 2], starts)
    with np.errstate(divide="ignore", invalid="ignore"):
        px = K[0, 0] * Vc[:, 0] / Vc[:, 2] + K[0, 2]
        py = K[1, 1] * Vc[:, 1] / Vc[:, 2] + K[1, 2]
        xa_ = np.clip(np.floor(np.minimum.reduceat(px, starts)), 0, W)
        xb_ = np.clip(np.ceil(np.maximum.reduceat(px, starts)) + 1, 0, W)
        ya_ = np.clip(np.floor(np.minimum.reduceat(py, starts)), 0, H)
        yb_ = np.clip(np.ceil(np.maximum.reduceat(py, starts)) + 1, 0, H)
    clipped = zmin < NEAR  # box unbounded: scan the whole image
    xa_[clipped], ya_[clipped], xb_[clipped], yb_[clipped] = 0, 0, W, H
    n_c = pa.planes[:, :3] @ R_cw.T
    c_c = pa.planes[:, 3] - pa.planes[:, :3] @ C
    front = c_c < 0
    # per primitive, front-facing planes first: slices instead of masks in the loop
    order = np.lexsort((~front, pa.plane_prim))
    with np.errstate(divide="ignore", invalid="ignore"):
        coef = (n_c[order] / c_c[order, None]).astype(F32)  # w = a x + b y + e
    face_of = (order + n_stuff).astype(np.int32)
    pstart = pa.prim_plane_start
    nfront = np.add.reduceat(front.astype(np.int32), pstart[:-1])
    nplanes = np.diff(pstart)
    ok = (zmax >= NEAR) & (nfront > 0) & (xb_ > xa_) & (yb_ > ya_)  # nfront == 0: camera inside
    if present is not None:
        ok &= present
    zinv_max = F32(1.0 / NEAR)
    bw, bh = xb_ - xa_, yb_ - ya_
    small = ok & (bw <= _SMALL) & (bh <= _SMALL)
    if small.any():
        _rasterize_small(np.flatnonzero(small), xa_, ya_, bw, bh, pstart, nfront, nplanes, coef, face_of,
                         rx, ry, zinv, fid, zinv_max)
    todo = np.flatnonzero(ok & ~small)
    rows = np.stack([np.nan_to_num(v[todo]) for v in (xa_, xb_, ya_, yb_)] +
                    [pstart[todo], nfront[todo], nplanes[todo]], 1).astype(int).tolist()
    for xa, xb, ya, yb, p0, nf, npl in rows:
        cf = coef[p0:p0 + npl]
        w = cf[:, 0, None, None] * rx[xa:xb] + (cf[:, 1, None] * ry[ya:yb] + cf[:, 2, None])[:, :, None]
        w_in = w[:nf].min(axis=0) if nf > 1 else w[0]
        zr = zinv[ya:yb, xa:xb]
        cover = (w_in > zr) & (w_in < zinv_max)
        if nf < npl:
            cover &= w_in >= w[nf:].max(axis=0)
        if not cover.any():
            continue
        zr[cover] = w_in[cover]
        if nf > 1:
            fid[ya:yb, xa:xb][cover] = face_of[p0 + w[:nf, cover].argmin(axis=0)]
        else:
            fid[ya:yb, xa:xb][cover] = face_of[p0]


def render_view(scene: Scene, epoch: int, K: np.ndarray, T_world_cam: np.ndarray,
                size: tuple[int, int], rng: np.random.Generator, noise: float = 0.02,
                placed: PlacedScene | None = None) -> RenderResult:
    """Render the scene at ``epoch`` (0 = map t0, 1 = live t1) from a camera pose.

    Pass ``placed = place_scene(scene)`` when rendering several views of a scene.
    ``rng`` only draws the sensor noise.
    """
    W, H = size
    layout, light = scene.layout, scene.lighting[epoch]
    R_wc = np.asarray(T_world_cam[:3, :3], dtype=np.float64)
    R_cw = R_wc.T
    C = np.asarray(T_world_cam[:3, 3], dtype=np.float64)
    Cf = tuple(float(c) for c in C)
    rx = ((np.arange(W) + 0.5 - K[0, 2]) / K[0, 0]).astype(F32)
    ry = ((np.arange(H) + 0.5 - K[1, 2]) / K[1, 1]).astype(F32)
    d = tuple(F32(R_wc[i, 0]) * rx[None, :] + (F32(R_wc[i, 1]) * ry + F32(R_wc[i, 2]))[:, None]
              for i in range(3))
    key = (id(layout), T_world_cam.tobytes(), K.tobytes(), size)
    if _STUFF_CACHE.get("key") != key:  # the same pose renders the same stuff (set #1, both epochs)
        _STUFF_CACHE.update(key=key, value=_stuff_layer(layout, Cf, d), layout=layout)
    zinv, fid = (a.copy() for a in _STUFF_CACHE["value"])

    placed = placed or place_scene(scene)
    pa, present = placed.arrays, placed.present[epoch]
    if placed.faces is None:
        stuff = _stuff_faces(layout)
        placed.faces, placed.n_stuff = _merge(stuff, pa, placed.instance[pa.plane_prim]), len(stuff.tex)
    faces = placed.faces
    if len(pa.plane_prim):
        _rasterize_prims(pa, K, R_cw, C, rx, ry, zinv, fid, placed.n_stuff, (W, H), present)

    return _shade(layout, light, faces, pa, present, K, R_cw, C, d, zinv, fid, rng, noise)


def _shade(layout: Layout, light: Lighting, faces: _Faces, pa: PlacedArrays, present: np.ndarray,
           K: np.ndarray, R_cw: np.ndarray, C: np.ndarray, d: tuple[np.ndarray, ...], zinv: np.ndarray,
           fid: np.ndarray, rng: np.random.Generator, noise: float) -> RenderResult:
    """Deferred shading of the z-buffer (full-image arrays; sky pixels are overwritten at the end)."""
    H, W = fid.shape
    Cf = tuple(float(c) for c in C)
    sky = fid < 0
    f = np.where(sky, 0, fid)
    with np.errstate(divide="ignore"):
        z = np.where(sky, F32(0), F32(1) / zinv)
    P = tuple(F32(Cf[i]) + z * d[i] for i in range(3))
    uvt = faces.uv.reshape(-1, 8).T  # rows: u = a.P + b, v = c.P + d per face
    u, v = (np.take(uvt[o], f) * P[0] + np.take(uvt[o + 1], f) * P[1] + np.take(uvt[o + 2], f) * P[2]
            + np.take(uvt[o + 3], f) for o in (0, 4))
    fit = np.flatnonzero(~np.take(faces.repeat, f))  # decal pixels (few): clamp, others repeat
    uf, vf = u.ravel()[fit], v.ravel()[fit]
    u -= np.floor(u)
    v -= np.floor(v)
    u.ravel()[fit] = np.clip(uf, 0.0, 0.999)
    v.ravel()[fit] = np.clip(vf, 0.0, 0.999)
    texel = np.take(faces.tex * (TILE * TILE), f) + (v * TILE).astype(np.int32) * TILE + (u * TILE).astype(np.int32)
    col = np.take(_bank_bgr_flat(), texel, axis=0)
    paint = ((f == 0) & _road_markings(layout, P[0], P[1]))
    lam = np.clip(faces.normal @ light.sun_dir, 0.0, None).astype(F32)
    shadow = _building_shadow(layout, light, P)
    if light.shadows:
        shadow |= (_object_shadows(pa, present, light, K, R_cw, C, (H, W)) > 0) & (f < N_GROUND)
    shade = F32(light.ambient) + F32(light.sun) * np.take(lam, f) * ~shadow
    fog = np.exp(z * F32(-1.0 / light.haze_m))
    wb = (light.rgb[::-1] * light.gain).astype(F32)
    face_col = faces.tint[:, ::-1] * wb  # BGR tint x white balance, per face
    if light.wet:  # wet road and paving: darker and a little bluish
        face_col[:N_GROUND] *= np.array([0.62, 0.58, 0.55], F32)
    haze = (light.sky_horizon[::-1] * wb).astype(F32)
    g = shade * fog
    col *= np.take(face_col, f, axis=0)
    if paint.any():  # road paint: bright, lightly textured
        col[paint] = col[paint] * F32(0.4) + wb * F32(0.6)
    col *= cv2.merge((g, g, g))
    col += cv2.merge([(1 - fog) * F32(c) for c in haze])
    # sky: gradient by ray elevation (smooth: computed on a coarse grid and resized)
    out = col
    if sky.any():
        ds = [a[::8, ::8] for a in d]
        e = np.clip(ds[2] * F32(2.0) / np.sqrt(ds[0] ** 2 + ds[1] ** 2 + ds[2] ** 2), 0, 1)[..., None]
        top = (light.sky_top[::-1] * wb).astype(F32)
        sky_img = cv2.resize(haze + (top - haze) * e, (W, H), interpolation=cv2.INTER_LINEAR)
        cv2.copyTo(sky_img, sky.astype(np.uint8), out)
    img = cv2.GaussianBlur(out, (3, 3), 0.6)
    if noise > 0:  # grey sensor noise: a random crop of a fixed field (cheaper than drawing it)
        nb = _noise_bank()
        if H <= nb.shape[0] and W <= nb.shape[1]:
            oy, ox = int(rng.integers(0, nb.shape[0] - H + 1)), int(rng.integers(0, nb.shape[1] - W + 1))
            grain = nb[oy:oy + H, ox:ox + W]
        else:
            grain = rng.standard_normal((H, W)).astype(F32)
        img += cv2.merge([grain * F32(noise)] * 3)
    bgr = cv2.convertScaleAbs(cv2.max(img, 0.0), alpha=255.0)  # saturates at 255
    instances = np.where(sky, 0, np.take(faces.instance, f)).astype(np.int32)
    return RenderResult(bgr, instances, z)
