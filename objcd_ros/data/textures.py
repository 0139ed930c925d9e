"""A fixed bank of procedural RGB texture tiles (64x64, float32 in [0, 1]).

The bank is built once per process from a fixed seed, so every scene and every
process sees the same tiles. Surfaces sample it either repeating (metres per
tile) or fitted to a face (decals: sign faces, posters, lamp housings).
Textures are deliberately varied: appearance features and image-based
fundamental-matrix estimation need structure to work with.
"""
from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from functools import lru_cache
from typing import Iterator

import cv2
import numpy as np

TILE = 64
_SEED = 20240605


def _periodic_noise(rng: np.random.Generator, beta: float, n: int = TILE) -> np.ndarray:
    """Tileable 1/f^beta noise in [0, 1], shape (n, n)."""
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    spec = (rng.normal(size=f.shape) + 1j * rng.normal(size=f.shape)) / f ** beta
    spec[0, 0] = 0.0
    img = np.fft.irfft2(spec, s=(n, n))
    img -= img.min()
    return img / max(img.max(), 1e-9)


def _rgb(gray: np.ndarray) -> np.ndarray:
    return np.repeat(gray[:, :, None], 3, axis=2)


def _noise_tile(rng, beta, contrast):
    g = 1.0 - contrast + contrast * _periodic_noise(rng, beta)
    tint = 1.0 + rng.normal(0, 0.04, 3)
    return _rgb(g) * tint


def _bricks(rng):
    t = np.empty((TILE, TILE, 3))
    t[:] = 0.75  # mortar
    rows, cols = 8, 4
    bh, bw = TILE // rows, TILE // cols
    for r in range(rows):
        off = (bw // 2) * (r % 2)
        for c in range(-1, cols + 1):
            x0 = c * bw + off + 1
            x1 = x0 + bw - 2
            v = rng.uniform(0.55, 1.0)
            xs = np.arange(x0, x1) % TILE
            t[r * bh + 1:(r + 1) * bh - 1, xs] = v * (1 + rng.normal(0, 0.05, 3))
    return t * (0.9 + 0.1 * _rgb(_periodic_noise(rng, 1.5)))


def _window_tile(rng):
    """One facade bay with a window (frame, glass with a reflection gradient)."""
    wall = 0.8 + 0.2 * _periodic_noise(rng, 1.2)
    t = _rgb(wall)
    x0, x1 = rng.integers(10, 20), rng.integers(44, 54)
    y0, y1 = rng.integers(8, 18), rng.integers(40, 54)
    t[y0 - 2:y1 + 2, x0 - 2:x1 + 2] = rng.uniform(0.2, 0.95)  # frame
    yy = np.linspace(0, 1, y1 - y0)[:, None]
    xx = np.linspace(0, 1, x1 - x0)[None, :]
    glass = 0.15 + 0.35 * np.clip(1.0 - (xx + yy) * rng.uniform(0.5, 1.2), 0, 1)
    t[y0:y1, x0:x1] = np.stack([glass * 0.9, glass * 0.95, glass * 1.1], axis=2)
    if rng.random() < 0.5:  # mullion
        xm = (x0 + x1) // 2
        t[y0:y1, xm - 1:xm + 1] = t[y0 - 1, x0 - 1]
    if rng.random() < 0.5:  # sill
        t[y1 + 2:y1 + 5, x0 - 4:x1 + 4] = 0.9
    return t


def _stripes(rng, n, vertical):
    k = np.arange(TILE) * n // TILE % 2
    a, b = rng.uniform(0.3, 1.0, 3), rng.uniform(0.3, 1.0, 3)
    line = np.where(k[:, None] == 0, a, b)
    t = np.repeat(line[None, :, :], TILE, axis=0) if vertical else np.repeat(line[:, None, :], TILE, axis=1)
    return t * (0.92 + 0.08 * _rgb(_periodic_noise(rng, 1.0)))


def _checker(rng, n):
    k = ((np.arange(TILE)[:, None] * n // TILE) + (np.arange(TILE)[None, :] * n // TILE)) % 2
    a, b = rng.uniform(0.3, 1.0, 3), rng.uniform(0.3, 1.0, 3)
    return np.where(k[:, :, None] == 0, a, b)


def _paving(rng):
    g = 0.85 + 0.15 * _periodic_noise(rng, 1.3)
    n = int(rng.choice([2, 4]))
    k = np.arange(TILE) % (TILE // n)
    grout = (k[:, None] < 2) | (k[None, :] < 2)
    g = np.where(grout, 0.55, g)
    return _rgb(g)


def _sign_decal(rng):
    """A sign face: background, border ring and a random glyph."""
    palette = [(1, 1, 1), (0.95, 0.75, 0.1), (0.1, 0.3, 0.8), (0.8, 0.1, 0.1), (0.1, 0.55, 0.25)]
    bg, border, glyph = (np.array(palette[i], dtype=float) for i in rng.choice(len(palette), 3, replace=False))
    t = np.empty((TILE, TILE, 3))
    t[:] = border
    t[5:-5, 5:-5] = bg
    img = np.ascontiguousarray(t)
    colour = tuple(float(c) for c in glyph)
    for _ in range(rng.integers(1, 4)):
        kind = rng.integers(0, 4)
        c = tuple(int(v) for v in rng.integers(18, 46, 2))
        if kind == 0:
            cv2.circle(img, c, int(rng.integers(4, 12)), colour, -1)
        elif kind == 1:
            w, h = (int(v) for v in rng.integers(3, 16, 2))
            cv2.rectangle(img, (c[0] - w, c[1] - h), (c[0] + w, c[1] + h), colour, -1)
        elif kind == 2:
            pts = rng.integers(14, 50, (3, 2)).astype(np.int32)
            cv2.fillConvexPoly(img, pts, colour)
        else:
            cv2.putText(img, str(int(rng.integers(1, 99))), (14, 42), cv2.FONT_HERSHEY_SIMPLEX,
                        0.8, colour, 3)
    return img


def _poster(rng):
    """An advertisement: colour blocks, a photo-like noise patch and text lines."""
    t = np.empty((TILE, TILE, 3))
    t[:] = rng.uniform(0.1, 1.0, 3)
    img = np.ascontiguousarray(t)
    for _ in range(rng.integers(2, 5)):
        x0, y0 = (int(v) for v in rng.integers(0, 48, 2))
        x1, y1 = x0 + int(rng.integers(8, 32)), y0 + int(rng.integers(6, 24))
        cv2.rectangle(img, (x0, y0), (x1, y1), tuple(float(v) for v in rng.uniform(0, 1, 3)), -1)
    y = int(rng.integers(0, 30))
    img[y:y + 24, 4:60] = img[y:y + 24, 4:60] * _rgb(0.5 + 0.5 * _periodic_noise(rng, 1.8)[:24, :56])
    for k in range(rng.integers(2, 5)):
        yy = 40 + 6 * k
        if yy < TILE - 2:
            x = 6
            while x < 56:
                w = int(rng.integers(3, 9))
                img[yy:yy + 3, x:min(x + w, 58)] = rng.uniform(0, 1) < 0.5
                x += w + 2
    return img


def _lamp_housing(rng):
    """A traffic-light front: dark housing with three lamps, one lit."""
    t = np.empty((TILE, TILE, 3))
    t[:] = rng.uniform(0.05, 0.25)
    img = np.ascontiguousarray(t)
    lit = int(rng.integers(0, 3))
    on = [(0.2, 0.2, 1.0), (0.2, 0.85, 1.0), (0.4, 1.0, 0.3)]  # BGR-agnostic RGB triples
    for k in range(3):
        c = on[k] if k == lit else tuple(0.15 + 0.1 * v for v in on[k])
        cv2.circle(img, (32, 11 + 21 * k), 8, c, -1)
    return img


def _car_side(rng):
    """Car body side: paint gradient and a dark window band."""
    g = 0.85 + 0.15 * np.linspace(1, 0, TILE)[:, None] * np.ones((1, TILE))
    t = _rgb(g)
    t[: TILE // 3, 4:-4] = 0.15 + 0.1 * _rgb(_periodic_noise(rng, 1.5))[: TILE // 3, 4:-4]
    t[TILE // 3:TILE // 3 + 2] = 0.4
    return t


def _foliage(rng):
    """Leaves: blotchy high-contrast noise with dark gaps."""
    g = _periodic_noise(rng, 0.8)
    g = np.where(g < 0.35, 0.25 * g, 0.55 + 0.45 * g)
    return _rgb(g) * (1.0 + rng.normal(0, 0.05, 3))


def _build_bank() -> tuple[np.ndarray, dict[str, list[int]]]:
    rng = np.random.default_rng(_SEED)
    tiles: list[np.ndarray] = []
    groups: dict[str, list[int]] = {}

    def add(group: str, tile: np.ndarray) -> None:
        groups.setdefault(group, []).append(len(tiles))
        tiles.append(np.clip(tile, 0.0, 1.0).astype(np.float32))

    for _ in range(6):
        add("asphalt", _noise_tile(rng, 0.9, 0.35))
    for _ in range(6):
        add("paving", _paving(rng))
    for _ in range(6):
        add("bricks", _bricks(rng))
    for _ in range(10):
        add("windows", _window_tile(rng))
    for _ in range(8):
        add("rough", _noise_tile(rng, 1.4, 0.5))
    for _ in range(6):
        add("smooth", _noise_tile(rng, 2.0, 0.25))
    for _ in range(6):
        add("stripes", _stripes(rng, int(rng.choice([2, 4, 6])), vertical=False))
    for _ in range(4):
        add("vstripes", _stripes(rng, int(rng.choice([2, 4, 8])), vertical=True))
    for _ in range(4):
        add("checker", _checker(rng, int(rng.choice([4, 8]))))
    for _ in range(20):
        add("sign", _sign_decal(rng))
    for _ in range(16):
        add("poster", _poster(rng))
    for _ in range(3):
        add("lamp", _lamp_housing(rng))
    for _ in range(3):
        add("car_side", _car_side(rng))
    for _ in range(4):  # appended last: earlier groups keep their tile indices
        add("foliage", _foliage(rng))
    return np.stack(tiles), groups


@lru_cache(maxsize=1)
def texture_bank() -> tuple[np.ndarray, dict[str, list[int]]]:
    """(tiles (T, 64, 64, 3) float32 RGB, {group name: tile indices})."""
    return _build_bank()


TOWNS = (0, 1, 2)  # 0: every tile; 1 / 2: disjoint halves of every texture group
_TOWN: ContextVar[int] = ContextVar("objcd_town", default=0)


@contextmanager
def town(k: int) -> Iterator[None]:
    """Within the block, ``pick`` draws from town ``k``'s tiles only.

    Towns 1 and 2 look different (disjoint facade, sign, poster, ... tiles), like
    the different CARLA maps the paper uses for training and testing.
    """
    if k not in TOWNS:
        raise ValueError(f"town must be one of {TOWNS}, got {k}")
    token = _TOWN.set(k)
    try:
        yield
    finally:
        _TOWN.reset(token)


def pick(group: str, rng: np.random.Generator) -> int:
    """A random tile index from a group (of the active town)."""
    ids = texture_bank()[1][group]
    k = _TOWN.get()
    if k:
        ids = ids[k - 1::2]
    return int(ids[int(rng.integers(len(ids)))])
