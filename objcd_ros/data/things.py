"""Builders of the "things" (one per category) from convex primitives.

Each builder returns primitives in the object's local frame (origin on the
ground at the object's footprint centre, +x is the object's front, z up) and
the footprint radius used for placement. A builder is called as
``builder(rng, side)`` where ``side`` (+1 / -1) is the local y direction that
points to the road (arms of street and traffic lights reach over it).
Appearance (shape variant, size, colour, texture) is drawn from ``rng``; another
draw gives a different-looking object of the same category (a "replaced" change).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .shapes import Material, Primitive, front_face
from .textures import pick

Builder = Callable[..., tuple[list[Primitive], float]]  # (rng, side, **variant)

METALS = [(0.55, 0.57, 0.6), (0.25, 0.27, 0.28), (0.15, 0.3, 0.2), (0.7, 0.7, 0.68), (0.12, 0.12, 0.13)]
PAINTS = [(0.8, 0.1, 0.1), (0.1, 0.2, 0.6), (0.9, 0.9, 0.9), (0.1, 0.1, 0.1), (0.5, 0.5, 0.52),
          (0.85, 0.75, 0.2), (0.2, 0.45, 0.25), (0.6, 0.3, 0.1), (0.4, 0.6, 0.8), (0.55, 0.1, 0.35)]
BIN_COLOURS = [(0.1, 0.4, 0.2), (0.3, 0.3, 0.32), (0.1, 0.3, 0.65), (0.85, 0.45, 0.05), (0.1, 0.1, 0.1),
               (0.7, 0.65, 0.2)]
SKIN = [(0.95, 0.8, 0.65), (0.75, 0.55, 0.4), (0.45, 0.3, 0.2), (0.9, 0.7, 0.55)]


def _jitter(rng: np.random.Generator, colour, amount: float = 0.08) -> tuple[float, float, float]:
    c = np.clip(np.asarray(colour) * (1.0 + rng.normal(0, amount, 3)), 0.02, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))


def _choice(rng: np.random.Generator, seq):
    return seq[int(rng.integers(len(seq)))]


def _mat(rng, group, colour, tile_m=0.5, fit=False) -> Material:
    return Material(pick(group, rng), _jitter(rng, colour), fit, tile_m)


def _prim(template, scale, pos, mats, yaw=0.0) -> Primitive:
    return Primitive(template, tuple(float(s) for s in scale), float(yaw),
                     tuple(float(p) for p in pos), mats if isinstance(mats, list) else [mats])


def _with_front(template: str, base: Material, front: Material, back: Material | None = None) -> list[Material]:
    """Per-face materials: ``front`` on the +x face, ``back`` on -x, ``base`` elsewhere."""
    from .shapes import templates

    nf = len(templates()[template].planes)
    mats = [base] * nf
    mats[front_face(template, (1, 0, 0))] = front
    if back is not None:
        mats[front_face(template, (-1, 0, 0))] = back
    return mats


def traffic_sign(rng, side):
    h = rng.uniform(2.0, 2.8)
    metal = _mat(rng, "smooth", _choice(rng, METALS[:3]), 0.3)
    prims = [_prim("cyl8", (0.07, 0.07, h), (0, 0, h / 2), metal)]
    shape = _choice(rng, ["plate_circle", "plate_octagon", "plate_triangle", "plate_triangle_down",
                          "plate_diamond", "plate_rect"])
    a = rng.uniform(0.55, 0.95) * (1.15 if "triangle" in shape else 1.0)
    w = a * (rng.uniform(1.0, 1.6) if shape == "plate_rect" else 1.0)
    face = Material(pick("sign", rng), _jitter(rng, (1, 1, 1), 0.05), True)
    prims.append(_prim(shape, (0.03, w, a), (0.05, 0, h - a / 2 + 0.05),
                       _with_front(shape, metal, face)))
    if rng.random() < 0.35:  # supplementary plate below
        sub = Material(pick("sign", rng), _jitter(rng, (1, 1, 1), 0.05), True)
        s = rng.uniform(0.3, 0.5)
        prims.append(_prim("plate_rect", (0.03, w, s), (0.05, 0, h - a - s / 2 - 0.02),
                           _with_front("plate_rect", metal, sub)))
    return prims, 0.4


def traffic_light(rng, side):
    H = rng.uniform(2.8, 4.0)
    metal = _mat(rng, "smooth", _choice(rng, METALS), 0.4)
    housing = _mat(rng, "rough", _choice(rng, [(0.12, 0.12, 0.12), (0.8, 0.7, 0.1), (0.2, 0.3, 0.2)]), 0.3)
    lamp = Material(pick("lamp", rng), (1.0, 1.0, 1.0), True)
    prims = [_prim("cyl8", (0.14, 0.14, H), (0, 0, H / 2), metal)]
    hb = (0.3, 0.36, 0.95)
    if rng.random() < 0.5:  # mast arm over the road
        L = rng.uniform(2.0, 4.0)
        y_end = side * L
        prims.append(_prim("box", (0.12, L, 0.12), (0, y_end / 2, H - 0.1), metal))
        prims.append(_prim("box", hb, (0.05, y_end, H - 0.7), _with_front("box", housing, lamp)))
    prims.append(_prim("box", hb, (0.22, 0, H - 0.55), _with_front("box", housing, lamp)))
    return prims, 0.5


def street_light(rng, side):
    H = rng.uniform(6.0, 9.0)
    metal = _mat(rng, "smooth", _choice(rng, METALS), 0.5)
    r = rng.uniform(0.14, 0.22)
    prims = [_prim("cyl8", (r, r, H), (0, 0, H / 2), metal),
             _prim("cyl8", (r * 1.8, r * 1.8, 0.6), (0, 0, 0.3), metal)]
    L = rng.uniform(1.2, 2.5)
    prims.append(_prim("box", (0.1, L, 0.1), (0, side * L / 2, H - 0.05), metal))
    head = _mat(rng, "smooth", _choice(rng, [(0.9, 0.9, 0.8), (0.3, 0.3, 0.3)]), 0.3)
    prims.append(_prim("box", (0.35, 0.7, 0.16), (0, side * L, H - 0.12), head))
    return prims, 0.5


def billboard(rng, side):
    W, Hh = rng.uniform(1.8, 3.5), rng.uniform(1.1, 2.0)
    z0 = rng.uniform(0.4, 2.2)
    frame = _mat(rng, "smooth", _choice(rng, METALS), 0.5)
    poster = Material(pick("poster", rng), _jitter(rng, (1, 1, 1), 0.05), True)
    back = Material(pick("poster", rng), _jitter(rng, (1, 1, 1), 0.05), True) if rng.random() < 0.5 else frame
    prims = [_prim("box", (0.14, W, Hh), (0, 0, z0 + Hh / 2), _with_front("box", frame, poster, back))]
    legs = [0.0] if rng.random() < 0.4 else [-W / 3, W / 3]
    for y in legs:
        prims.append(_prim("cyl6", (0.12, 0.12, z0), (0, y, z0 / 2), frame))
    return prims, max(W / 2, 0.6)


def bus_stop(rng, side):
    W, D, H = rng.uniform(3.0, 4.5), rng.uniform(1.3, 1.7), rng.uniform(2.3, 2.7)
    frame = _mat(rng, "smooth", _choice(rng, METALS), 0.5)
    glass = _mat(rng, "smooth", (0.45, 0.55, 0.6), 1.0)
    roof = _mat(rng, _choice(rng, ["stripes", "rough"]), _choice(rng, PAINTS), 0.5)
    prims = [_prim("box", (D + 0.2, W + 0.2, 0.12), (0, 0, H), roof),
             _prim("box", (0.05, W, H - 0.3), (-D / 2, 0, (H - 0.3) / 2 + 0.15), glass)]
    poster = Material(pick("poster", rng), (1.0, 1.0, 1.0), True)
    end = _choice(rng, [-1, 1]) * W / 2
    prims.append(_prim("box", (D * 0.9, 0.06, H - 0.5), (0, end, (H - 0.5) / 2 + 0.2),
                       [poster]))
    for y in (-W / 2, W / 2):
        prims.append(_prim("box", (0.08, 0.08, H), (D / 2, y, H / 2), frame))
    if rng.random() < 0.7:
        wood = _mat(rng, "stripes", (0.55, 0.35, 0.2), 0.4)
        prims.append(_prim("box", (0.4, W * 0.6, 0.06), (-D / 2 + 0.3, 0, 0.45), wood))
    return prims, max(W / 2, 1.2)


def trash_bin(rng, side):
    colour = _choice(rng, BIN_COLOURS)
    body = _mat(rng, _choice(rng, ["rough", "stripes", "vstripes"]), colour, 0.4)
    lid = _mat(rng, "smooth", _jitter(rng, colour, 0.2), 0.4)
    h = rng.uniform(0.8, 1.15)
    if rng.random() < 0.5:
        w, d = rng.uniform(0.45, 0.65), rng.uniform(0.45, 0.65)
        prims = [_prim("box", (d, w, h), (0, 0, h / 2), body),
                 _prim("box", (d + 0.06, w + 0.06, 0.08), (0, 0, h + 0.04), lid)]
    else:
        r = rng.uniform(0.45, 0.6)
        prims = [_prim("cyl8", (r, r, h), (0, 0, h / 2), body),
                 _prim("cyl8", (r * 1.1, r * 1.1, 0.08), (0, 0, h + 0.04), lid)]
    return prims, 0.45


def car(rng, side, paint=None):
    L, Wd = rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9)
    paint = _choice(rng, PAINTS) if paint is None else paint
    body = _mat(rng, "smooth", paint, 1.0)
    cabin_side = Material(pick("car_side", rng), _jitter(rng, paint), True)
    glass = _mat(rng, "smooth", (0.15, 0.17, 0.2), 1.0)
    tyre = _mat(rng, "rough", (0.08, 0.08, 0.08), 0.3)
    hb = rng.uniform(0.65, 0.85)
    prims = [_prim("box", (L, Wd, hb), (0, 0, 0.3 + hb / 2), body)]
    cl = L * rng.uniform(0.45, 0.6)
    from .shapes import templates

    cab_mats = [cabin_side] * len(templates()["cabin"].planes)
    cab_mats[front_face("cabin", (0, 0, 1))] = body
    cab_mats[front_face("cabin", (1, 0, 0.6))] = glass
    cab_mats[front_face("cabin", (-1, 0, 0.6))] = glass
    ch = rng.uniform(0.45, 0.6)
    prims.append(_prim("cabin", (cl, Wd * 0.92, ch), (-0.05 * L, 0, 0.3 + hb + ch / 2), cab_mats))
    for x in (-0.32 * L, 0.32 * L):  # one axle per pair of wheels (seen as wheels from the side)
        prims.append(_prim("wheel", (0.62, Wd - 0.05, 0.62), (x, 0, 0.31), tyre))
    return prims, L / 2 + 0.3


def bench(rng, side):
    L = rng.uniform(1.4, 2.0)
    wood = _mat(rng, "stripes", _choice(rng, [(0.55, 0.35, 0.2), (0.3, 0.3, 0.3), (0.2, 0.35, 0.2)]), 0.3)
    metal = _mat(rng, "smooth", _choice(rng, METALS), 0.3)
    prims = [_prim("box", (0.45, L, 0.06), (0, 0, 0.45), wood)]
    if rng.random() < 0.8:
        prims.append(_prim("box", (0.06, L, 0.4), (-0.22, 0, 0.75), wood))
    for y in (-0.4 * L, 0.4 * L):
        prims.append(_prim("box", (0.45, 0.07, 0.42), (0, y, 0.21), metal))
    return prims, L / 2 + 0.2


def bollard(rng, side):
    h = rng.uniform(0.7, 1.1)
    col = _choice(rng, [(0.3, 0.3, 0.3), (0.1, 0.1, 0.1), (0.85, 0.75, 0.1), (0.8, 0.8, 0.8), (0.7, 0.1, 0.1)])
    body = _mat(rng, _choice(rng, ["stripes", "rough", "smooth"]), col, h / 2)
    r = rng.uniform(0.12, 0.22)
    if rng.random() < 0.6:
        prims = [_prim("cyl8", (r, r, h), (0, 0, h / 2), body),
                 _prim("cyl8", (r * 1.2, r * 1.2, 0.06), (0, 0, h + 0.03), body)]
    else:
        prims = [_prim("box", (r, r, h), (0, 0, h / 2), body)]
    return prims, 0.3


def traffic_cone(rng, side):
    h = rng.uniform(0.5, 0.8)
    col = _choice(rng, [(0.95, 0.35, 0.05), (0.9, 0.2, 0.1), (0.95, 0.8, 0.1)])
    body = Material(pick("stripes", rng), _jitter(rng, col), False, h / 2)
    base = _mat(rng, "rough", (0.1, 0.1, 0.1), 0.3)
    return [_prim("cone", (0.32, 0.32, h), (0, 0, 0.04 + h / 2), body),
            _prim("box", (0.42, 0.42, 0.04), (0, 0, 0.02), base)], 0.3


def pedestrian(rng, side):
    H = rng.uniform(1.5, 1.9)
    top = _mat(rng, _choice(rng, ["checker", "stripes", "rough", "smooth"]), _choice(rng, PAINTS), 0.25)
    legs = _mat(rng, _choice(rng, ["rough", "smooth"]), _choice(rng, PAINTS[1:5]), 0.3)
    skin = _mat(rng, "smooth", _choice(rng, SKIN), 0.2)
    hair = _mat(rng, "rough", _choice(rng, [(0.1, 0.07, 0.05), (0.5, 0.35, 0.2), (0.7, 0.7, 0.7)]), 0.2)
    lh, th = 0.47 * H, 0.33 * H
    stance = rng.uniform(0.2, 0.34)  # legs as one box: width of the stance
    prims = [_prim("box", (0.16, stance, lh), (0, 0, lh / 2), legs),
             _prim("box", (0.26, 0.62, th), (0, 0, lh + th / 2), top)]  # torso with arms
    hh = H - lh - th
    prims.append(_prim("box", (0.2, 0.18, hh * 0.85), (0, 0, lh + th + hh * 0.43), skin))
    if rng.random() < 0.7:
        prims.append(_prim("box", (0.22, 0.2, 0.06), (-0.01, 0, H - 0.04), hair))
    return prims, 0.4


BUILDERS: dict[str, Builder] = {
    "traffic_sign": traffic_sign, "traffic_light": traffic_light, "street_light": street_light,
    "billboard": billboard, "bus_stop": bus_stop, "trash_bin": trash_bin, "car": car,
    "bench": bench, "bollard": bollard, "traffic_cone": traffic_cone, "pedestrian": pedestrian,
}


# --- non-annotated clutter: trees, hedges, facade depth (pilasters, awnings) ---------------


def tree(rng) -> list[Primitive]:
    """A street tree: trunk and a leafy crown (local frame, origin at the trunk foot)."""
    h = rng.uniform(2.0, 3.2)
    bark = _mat(rng, "rough", (0.35, 0.25, 0.18), 0.5)
    leaves = _mat(rng, "foliage", _choice(rng, [(0.3, 0.5, 0.2), (0.25, 0.42, 0.18), (0.4, 0.55, 0.25)]), 0.8)
    r, ch = rng.uniform(1.0, 1.6), rng.uniform(1.8, 3.0)
    return [_prim("cyl6", (0.28, 0.28, h + 0.3), (0, 0, (h + 0.3) / 2), bark),
            _prim("cyl8", (2 * r, 2 * r, ch), (0, 0, h + ch / 2), leaves, yaw=rng.uniform(0, 1))]


def hedge(rng, length: float) -> list[Primitive]:
    h = rng.uniform(0.7, 1.2)
    leaves = _mat(rng, "foliage", _choice(rng, [(0.25, 0.45, 0.18), (0.2, 0.36, 0.15)]), 0.6)
    return [_prim("box", (rng.uniform(0.6, 0.9), length, h), (0, 0, h / 2), leaves)]


def pilaster(rng, height: float, tint) -> list[Primitive]:
    """A shop-front pillar standing proud of the facade (local +x points away from it)."""
    return [_prim("box", (0.35, rng.uniform(0.4, 0.7), height), (0, 0, height / 2), _mat(rng, "smooth", tint, 1.0))]


def awning(rng, width: float) -> list[Primitive]:
    cloth = _mat(rng, "vstripes", _choice(rng, PAINTS), 0.8)
    d, z = rng.uniform(0.9, 1.4), rng.uniform(2.5, 3.0)
    return [_prim("box", (d, width, 0.12), (d / 2, 0, z), cloth)]


def place_object(prims: list[Primitive], x: float, y: float, z: float, yaw: float) -> list[Primitive]:
    """Move local primitives to a world position and heading."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for p in prims:
        px, py, pz = p.pos
        out.append(Primitive(p.template, p.scale, p.yaw + yaw,
                             (x + c * px - s * py, y + s * px + c * py, z + pz), p.materials))
    return out
