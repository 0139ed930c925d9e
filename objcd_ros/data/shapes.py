"""Convex primitives (unit templates) and their placement in the world.

A primitive is a convex polytope ``{X : n_i . X <= c_i}``. Templates live in a
unit frame; a placed primitive has a non-uniform scale, a yaw and a position.
Each face carries a material (texture tile, tint, fit-or-repeat mapping); the
texture coordinates of a face are affine functions of the world point, so the
same surface point gets the same texel from every viewpoint.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class Template:
    """A unit convex polytope: planes (k, 4) as [n, c], vertices (v, 3), fit maps (k, 2, 4)."""

    planes: np.ndarray
    verts: np.ndarray
    fit: np.ndarray  # per face: u = fit[f,0,:3].p + fit[f,0,3], v likewise, in [0, 1] on the face


@dataclass
class Material:
    """Texture tile, RGB tint, mapping mode and tile size (metres, repeat mode)."""

    tex: int
    tint: tuple[float, float, float]
    fit: bool = False
    tile_m: float = 1.0


@dataclass
class Primitive:
    """A placed template. ``materials`` has one entry per face (or one for all)."""

    template: str
    scale: tuple[float, float, float]
    yaw: float
    pos: tuple[float, float, float]
    materials: list[Material]


def _face_fit(n: np.ndarray, fv: np.ndarray) -> np.ndarray:
    """Affine maps (u, v) fitting the face's vertex extent to [0, 1] (v downwards)."""
    up = np.array([0.0, 0.0, 1.0])
    if abs(n[2]) > 0.9:
        eu, ev = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    else:
        eu = np.cross(up, n)
        eu /= np.linalg.norm(eu)
        ev = -np.cross(n, eu)  # downward along the face
        ev /= np.linalg.norm(ev)
    out = np.zeros((2, 4))
    for row, e in enumerate((eu, ev)):
        p = fv @ e
        lo, span = p.min(), max(p.max() - p.min(), 1e-9)
        out[row, :3] = e / span
        out[row, 3] = -lo / span
    return out


def _from_vertices(verts: np.ndarray) -> Template:
    """Template from the vertices of a convex polytope (planes by convex hull)."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(verts)
    planes: list[np.ndarray] = []
    for eq in hull.equations:  # n . x + d <= 0 inside
        n, c = eq[:3], -eq[3]
        if not any(np.allclose(n, p[:3], atol=1e-6) and abs(c - p[3]) < 1e-6 for p in planes):
            planes.append(np.r_[n, c])
    P = np.array(planes)
    fits = []
    for p in P:
        on = np.abs(verts @ p[:3] - p[3]) < 1e-6
        fits.append(_face_fit(p[:3], verts[on]))
    return Template(P, verts.astype(np.float64), np.array(fits))


def _ngon(n: int, phase: float = 0.0) -> np.ndarray:
    a = phase + 2 * math.pi * np.arange(n) / n
    return 0.5 * np.stack([np.cos(a), np.sin(a)], axis=1)


def _prism_z(poly: np.ndarray, top_scale: float = 1.0) -> np.ndarray:
    """Vertices of an extrusion of a 2D polygon (x, y) along z in [-0.5, 0.5]."""
    bottom = np.c_[poly, -0.5 * np.ones(len(poly))]
    top = np.c_[poly * top_scale, 0.5 * np.ones(len(poly))]
    return np.vstack([bottom, top])


def _plate_x(poly: np.ndarray) -> np.ndarray:
    """A plate: 2D polygon in the (y, z) plane extruded along x in [-0.5, 0.5]."""
    return np.vstack([np.c_[-0.5 * np.ones(len(poly)), poly], np.c_[0.5 * np.ones(len(poly)), poly]])


def _axis_y(v: np.ndarray) -> np.ndarray:
    """Swap a z-axis shape to a y-axis one (wheels)."""
    return v[:, [0, 2, 1]]


@lru_cache(maxsize=1)
def templates() -> dict[str, Template]:
    """All unit templates by name (built once per process)."""
    box = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    tri = np.array([[0.0, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    square = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    shapes = {
        "box": box,
        "cyl6": _prism_z(_ngon(6)),
        "cyl8": _prism_z(_ngon(8, math.pi / 8)),
        "cone": _prism_z(_ngon(8, math.pi / 8), top_scale=0.2),
        "wheel": _axis_y(_prism_z(_ngon(8, math.pi / 8))),
        "cabin": _prism_z(square),
        "plate_circle": _plate_x(_ngon(12)),
        "plate_octagon": _plate_x(_ngon(8, math.pi / 8)),
        "plate_triangle": _plate_x(tri),
        "plate_triangle_down": _plate_x(tri * [1.0, -1.0]),
        "plate_diamond": _plate_x(_ngon(4)),
        "plate_rect": _plate_x(square),
    }
    # the car cabin: a box whose top is narrower front-to-back (x)
    cab = shapes["cabin"].copy()
    cab[cab[:, 2] > 0, 0] *= 0.65
    shapes["cabin"] = cab
    return {name: _from_vertices(v) for name, v in shapes.items()}


def front_face(name: str, direction=(1.0, 0.0, 0.0)) -> int:
    """Index of the template face whose normal is closest to ``direction``."""
    return int(np.argmax(templates()[name].planes[:, :3] @ np.asarray(direction, dtype=float)))


@dataclass
class PlacedArrays:
    """All planes/vertices/face maps of a list of primitives, in world coordinates."""

    planes: np.ndarray  # (P, 4) n . X <= c
    plane_prim: np.ndarray  # (P,) primitive index of each plane
    prim_plane_start: np.ndarray  # (N+1,) plane offsets
    verts: np.ndarray  # (V, 3)
    prim_vert_start: np.ndarray  # (N+1,)
    uv: np.ndarray  # (P, 2, 4) texture maps u, v = A . X + b (tile units)
    tex: np.ndarray  # (P,) tile index
    tint: np.ndarray  # (P, 3)
    repeat: np.ndarray  # (P,) bool


def place(prims: list[Primitive]) -> PlacedArrays:
    """World-space arrays of the primitives, vectorised per template.

    Primitives keep their input order (planes and vertices are contiguous per
    primitive), so a per-primitive attribute such as the instance id can be
    indexed with ``plane_prim``.
    """
    tpl = templates()
    n = len(prims)
    if n == 0:
        z = np.zeros((0,))
        return PlacedArrays(np.zeros((0, 4)), z.astype(int), np.zeros(1, int), np.zeros((0, 3)),
                            np.zeros(1, int), np.zeros((0, 2, 4), np.float32), z.astype(int),
                            np.zeros((0, 3), np.float32), z.astype(bool))
    nplanes = np.array([len(tpl[p.template].planes) for p in prims])
    nverts = np.array([len(tpl[p.template].verts) for p in prims])
    ps = np.r_[0, np.cumsum(nplanes)]
    vs = np.r_[0, np.cumsum(nverts)]
    P, V = int(ps[-1]), int(vs[-1])
    planes = np.empty((P, 4))
    verts = np.empty((V, 3))
    uv = np.empty((P, 2, 4))
    mats: list[Material] = []
    for p, nf in zip(prims, nplanes.tolist()):  # one material per face
        mats.extend(p.materials if len(p.materials) == nf else p.materials[:1] * nf)
    tex = np.array([m.tex for m in mats], dtype=np.int64)
    tint = np.array([m.tint for m in mats], dtype=np.float64)
    fit = np.array([m.fit for m in mats], dtype=bool)
    tile = np.array([m.tile_m for m in mats], dtype=np.float64)
    by_tpl: dict[str, list[int]] = {}
    for k, p in enumerate(prims):
        by_tpl.setdefault(p.template, []).append(k)
    up = np.array([0.0, 0.0, 1.0])
    for name, idx in by_tpl.items():
        t = tpl[name]
        idx_a = np.array(idx)
        S = np.array([prims[k].scale for k in idx], dtype=np.float64)  # (m, 3)
        yaw = np.array([prims[k].yaw for k in idx])
        pos = np.array([prims[k].pos for k in idx], dtype=np.float64)
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.zeros((len(idx), 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
        n_loc = t.planes[None, :, :3] / S[:, None, :]
        norm = np.linalg.norm(n_loc, axis=2)
        n_w = np.einsum("mij,mkj->mki", R, n_loc / norm[..., None])
        c_w = t.planes[None, :, 3] / norm + np.einsum("mki,mi->mk", n_w, pos)
        v_w = np.einsum("mij,mvj->mvi", R, t.verts[None] * S[:, None, :]) + pos[:, None, :]
        M = np.transpose(R, (0, 2, 1)) / S[:, :, None]  # template coords q = M (X - pos)
        A_fit = np.einsum("kaj,mji->mkai", t.fit[:, :, :3], M)  # (m, k, 2, 3)
        b_fit = t.fit[None, :, :, 3] - np.einsum("mkai,mi->mka", A_fit, pos)
        horiz = np.abs(n_w[..., 2]) > 0.9
        eu = np.stack([-n_w[..., 1], n_w[..., 0], np.zeros_like(n_w[..., 0])], axis=-1)
        eu /= np.maximum(np.linalg.norm(eu, axis=-1, keepdims=True), 1e-12)
        ev = np.broadcast_to(-up, eu.shape).copy()
        eu = np.where(horiz[..., None], R[:, None, :, 0], eu)
        ev = np.where(horiz[..., None], R[:, None, :, 1], ev)
        rows = (ps[idx_a][:, None] + np.arange(len(t.planes))[None, :]).ravel()
        tl = tile[rows].reshape(len(idx), -1)[..., None]
        A_rep = np.stack([eu, ev], axis=2) / tl[..., None]
        b_rep = -np.einsum("mkai,mi->mka", A_rep, pos)
        is_fit = fit[rows].reshape(len(idx), -1)[..., None, None]
        A = np.where(is_fit, A_fit, A_rep)
        b = np.where(is_fit[..., 0], b_fit, b_rep)
        planes[rows, :3] = n_w.reshape(-1, 3)
        planes[rows, 3] = c_w.ravel()
        uv[rows, :, :3] = A.reshape(-1, 2, 3)
        uv[rows, :, 3] = b.reshape(-1, 2)
        vrows = (vs[idx_a][:, None] + np.arange(len(t.verts))[None, :]).ravel()
        verts[vrows] = v_w.reshape(-1, 3)
    plane_prim = np.repeat(np.arange(n), nplanes)
    return PlacedArrays(planes, plane_prim, ps, verts, vs, uv.astype(np.float32), tex,
                        tint.astype(np.float32), ~fit)
