"""Street scenes: layout ("stuff"), object slots over two epochs, illumination.

A scene is one street along the world x axis. Each object *slot* is a place
with a status between the map epoch t0 and the live epoch t1: unchanged,
removed (exists at t0 only), added (t1 only) or replaced (another category or
another appearance of the same category at the same place). The instance id of
a slot is the same in both epochs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import textures
from .catalogue import Model, StreetCatalogue, catalogue_for, parse_reuse, DEFAULT_REUSE
from .categories import CATEGORY_IDS
from .shapes import Material, Primitive
from .textures import pick
from .things import BUILDERS, awning, hedge, pilaster, place_object, tree

# Slot statuses (generator side; see categories.STATUSES for the per-view names).
UNCHANGED, REMOVED, ADDED, REPLACED = "unchanged", "removed", "added", "replaced"

# Placement zones: where a category can stand, with relative frequencies.
ZONES: dict[str, dict[str, float]] = {
    "curb": {"traffic_sign": 5.0, "traffic_light": 1.5, "street_light": 0.15, "bollard": 2.0,
             "trash_bin": 0.8, "traffic_cone": 0.4},
    "sidewalk": {"bench": 1.0, "trash_bin": 1.2, "pedestrian": 2.5, "billboard": 0.8, "bus_stop": 0.3},
    "road_edge": {"car": 2.0, "traffic_cone": 0.8, "pedestrian": 0.4},

}
RUNS = {"bollard": (3, 6, 1.6), "traffic_cone": (2, 5, 1.2)}  # (min, max, spacing m)
ZONE_GAP_M = {"curb": 6.0, "sidewalk": 7.0, "road_edge": 7.0}  # mean free gap between slots
LIGHT_SPACING_M = (22.0, 30.0)  # street lights stand regularly along the curb


@dataclass
class ChangeShares:
    """Share of slots of each status (normalised on use)."""

    unchanged: float = 0.7
    removed: float = 0.09
    added: float = 0.09
    replaced: float = 0.12

    def probabilities(self) -> np.ndarray:
        p = np.array([self.unchanged, self.removed, self.added, self.replaced], dtype=float)
        if np.any(p < 0) or p.sum() <= 0:
            raise ValueError(f"change shares must be >= 0 and not all 0, got {p.tolist()}")
        return p / p.sum()


@dataclass
class Lighting:
    """Illumination of one epoch (sun direction, intensities, white balance)."""

    sun_dir: np.ndarray  # unit vector towards the sun (world)
    ambient: float
    sun: float
    rgb: np.ndarray  # colour-temperature multipliers (R, G, B)
    gain: float
    sky_top: np.ndarray
    sky_horizon: np.ndarray
    shadows: bool
    haze_m: float
    wet: bool = False  # rain-wet ground: darker road and paving (overcast only)

    def as_dict(self) -> dict:
        return {"sun_azimuth_deg": round(math.degrees(math.atan2(self.sun_dir[1], self.sun_dir[0])), 2),
                "sun_elevation_deg": round(math.degrees(math.asin(self.sun_dir[2])), 2),
                "ambient": round(self.ambient, 3), "sun": round(self.sun, 3),
                "rgb": [round(float(v), 3) for v in self.rgb], "gain": round(self.gain, 3),
                "shadows": self.shadows, "wet": self.wet}


def _kelvin_rgb(k: float) -> np.ndarray:
    """Rough white-balance multipliers for a colour temperature (normalised to G)."""
    t = (k - 6500.0) / 2500.0
    return np.array([1.0 - 0.18 * t, 1.0, 1.0 + 0.22 * t]).clip(0.6, 1.4)


def sample_lighting(rng: np.random.Generator) -> Lighting:
    az = rng.uniform(0, 2 * math.pi)
    el = math.radians(rng.uniform(18, 65))
    sun_dir = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    overcast = rng.random() < 0.22
    ambient = rng.uniform(0.55, 0.8) if overcast else rng.uniform(0.3, 0.5)
    sun = rng.uniform(0.1, 0.25) if overcast else rng.uniform(0.5, 0.85)
    kelvin = rng.uniform(5000, 7500)
    sky = np.array([0.45, 0.65, 0.95]) if not overcast else np.array([0.7, 0.72, 0.75])
    wet = overcast and rng.random() < 0.5
    return Lighting(sun_dir, ambient, sun, _kelvin_rgb(kelvin), rng.uniform(0.8, 1.2),
                    sky * rng.uniform(0.8, 1.1, 3), np.array([0.85, 0.88, 0.92]) * rng.uniform(0.85, 1.05, 3),
                    not overcast, rng.uniform(60, 120) if wet else rng.uniform(90, 200), wet)


# natural paving colours: grey concrete, beige stone, dark granite, red brick
PAVING = [(0.72, 0.72, 0.71), (0.78, 0.74, 0.66), (0.55, 0.55, 0.56), (0.66, 0.5, 0.44)]

LUT_STEP_M = 0.25  # building edges lie on this grid, so a lookup table is exact


@dataclass
class Buildings:
    """Facades of one street side: x edges (B+1,), heights (B,), materials (B,)."""

    edges: np.ndarray
    heights: np.ndarray
    materials: list[Material]
    _lut: np.ndarray | None = field(default=None, repr=False)

    def lut(self) -> np.ndarray:
        """Building index per LUT_STEP_M cell from edges[0] (exact: edges lie on the grid)."""
        if self._lut is None:
            cells = np.arange(self.edges[0], self.edges[-1], LUT_STEP_M) + LUT_STEP_M / 2
            self._lut = np.clip(np.searchsorted(self.edges, cells) - 1, 0,
                                len(self.heights) - 1).astype(np.int32)
        return self._lut

    def index(self, x: np.ndarray) -> np.ndarray:
        """Building index at world x (clamped to the first/last building)."""
        lut = self.lut()
        k = ((x - np.float32(self.edges[0])) * np.float32(1.0 / LUT_STEP_M)).astype(np.int32)
        return np.take(lut, np.clip(k, 0, len(lut) - 1))


@dataclass
class Layout:
    """The stuff of a street: road, curbs, sidewalks, facades and markings."""

    road_half: float  # road half width (m)
    sidewalk: float  # sidewalk width (m)
    curb_h: float
    lanes: int
    crosswalks: list[float]
    road_mat: Material
    sidewalk_mats: tuple[Material, Material]
    curb_mat: Material
    buildings: tuple[Buildings, Buildings]  # (left y>0, right y<0)
    _facade_lut: np.ndarray | None = field(default=None, repr=False)

    @property
    def facade_y(self) -> float:
        return self.road_half + self.sidewalk

    @property
    def facade_heights(self) -> np.ndarray:
        """Heights of all facades, left side first (float32)."""
        return np.concatenate([b.heights for b in self.buildings]).astype(np.float32)

    def facade_faces(self, x: np.ndarray, is_left: np.ndarray) -> np.ndarray:
        """Facade index (left buildings first, then right) at world x on each side."""
        left, right = self.buildings
        if self._facade_lut is None:
            assert left.edges[0] == right.edges[0]
            tabs = [b.lut() for b in (left, right)]
            n = max(len(t) for t in tabs)
            tabs = [np.pad(t, (0, n - len(t)), mode="edge") for t in tabs]
            self._facade_lut = np.concatenate([tabs[0], tabs[1] + len(left.heights)]).astype(np.int32)
        lut = self._facade_lut
        n = len(lut) // 2
        with np.errstate(invalid="ignore"):  # non-finite x (rays parallel to a facade) -> clamped
            k = ((x - np.float32(left.edges[0])) * np.float32(1.0 / LUT_STEP_M)).astype(np.int32)
        np.clip(k, 0, n - 1, out=k)
        k += np.multiply(~is_left, np.int32(n), dtype=np.int32)
        return np.take(lut, k)


@dataclass
class Slot:
    """One object place over the two epochs."""

    instance_id: int
    status: str
    zone: str
    side: int
    x: float
    y: float
    yaw: float
    categories: tuple[str | None, str | None]  # (t0, t1); None where absent
    prims: tuple[list[Primitive], list[Primitive]]
    models: tuple[Model | None, Model | None] = (None, None)  # catalogue model per epoch


@dataclass
class Scene:
    layout: Layout
    slots: list[Slot]
    lighting: tuple[Lighting, Lighting]
    x_range: tuple[float, float]
    meta: dict = field(default_factory=dict)
    clutter: list[Primitive] = field(default_factory=list)  # trees, hedges, facade parts (instance 0)

    def epoch_primitives(self, epoch: int) -> tuple[list[Primitive], list[int]]:
        """All primitives present at ``epoch`` and their instance ids."""
        prims: list[Primitive] = []
        ids: list[int] = []
        for s in self.slots:
            ps = s.prims[epoch]
            prims.extend(ps)
            ids.extend([s.instance_id] * len(ps))
        return prims, ids

    def slot(self, instance_id: int) -> Slot:
        return self.slots[instance_id - 1]


def _buildings(rng: np.random.Generator, x0: float, x1: float) -> Buildings:
    x = round((x0 - 30.0) / LUT_STEP_M) * LUT_STEP_M
    edges = [x - 200.0]
    edges.append(x)
    while x < x1 + 200.0:
        x += round(rng.uniform(7, 22) / LUT_STEP_M) * LUT_STEP_M
        edges.append(x)
    n = len(edges) - 1
    heights = rng.uniform(5, 24, n)
    gaps = rng.random(n) < 0.08
    heights[gaps] = 0.0
    mats = []
    for _ in range(n):
        group = "windows" if rng.random() < 0.7 else "bricks"
        base = np.array([0.85, 0.8, 0.72]) * rng.uniform(0.55, 1.1) * rng.uniform(0.82, 1.1, 3)
        mats.append(Material(pick(group, rng), tuple(np.clip(base, 0.05, 1.0)), False,
                             rng.uniform(2.5, 3.5) if group == "windows" else rng.uniform(1.0, 2.0)))
    return Buildings(np.array(edges), heights, mats)


def sample_layout(rng: np.random.Generator, x_range: tuple[float, float]) -> Layout:
    lanes = int(rng.integers(2, 5))
    road_half = lanes * rng.uniform(3.0, 3.6) / 2
    grey = np.array([0.5, 0.5, 0.52]) * rng.uniform(0.7, 1.2)
    road = Material(pick("asphalt", rng), tuple(np.clip(grey, 0, 1)), False, rng.uniform(1.5, 3.0))
    pav = np.array(PAVING[_draw(rng, [4, 3, 2, 1])]) * rng.uniform(0.85, 1.1)  # one brightness, no hue shift
    sw = [Material(pick("paving", rng), tuple(np.clip(pav * rng.uniform(0.95, 1.05), 0, 1)), False,
                   rng.uniform(0.6, 1.5)) for _ in range(2)]
    curb = Material(pick("smooth", rng), (0.7, 0.7, 0.7), False, 0.5)
    cross = [float(rng.uniform(*x_range))] if rng.random() < 0.4 else []
    return Layout(road_half, rng.uniform(3.0, 5.5), 0.15, lanes, cross, road, (sw[0], sw[1]), curb,
                  (_buildings(rng, *x_range), _buildings(rng, *x_range)))


def _zone_y(layout: Layout, zone: str, side: int, rng: np.random.Generator) -> tuple[float, float]:
    """(y, ground z) of a placement in a zone on a side (+1 left, -1 right)."""
    r, w = layout.road_half, layout.sidewalk
    if zone == "curb":
        return side * (r + rng.uniform(0.3, 0.6)), layout.curb_h
    if zone == "sidewalk":
        return side * (r + rng.uniform(1.2, max(1.3, w - 0.8))), layout.curb_h
    return side * (r - rng.uniform(0.9, 1.2)), 0.0


def _facing(zone: str, category: str, side: int, rng: np.random.Generator) -> float:
    """Object yaw: signs/lights face oncoming traffic, furniture faces the street."""
    if category in ("traffic_sign", "traffic_light", "street_light"):
        base = math.pi if rng.random() < 0.8 else -side * math.pi / 2
        return base + rng.normal(0, 0.25)
    if category in ("billboard", "bus_stop", "bench"):
        base = -side * math.pi / 2 if rng.random() < 0.75 else math.pi
        return base + rng.normal(0, 0.2)
    if category == "car":
        return (0.0 if rng.random() < 0.6 else math.pi) + rng.normal(0, 0.05)
    return rng.uniform(-math.pi, math.pi)


def _draw(rng: np.random.Generator, weights) -> int:
    """Index drawn with probability proportional to ``weights`` (cheaper than rng.choice)."""
    c = np.cumsum(weights)
    return min(int(np.searchsorted(c, rng.random() * c[-1], side="right")), len(c) - 1)


def _pick_category(rng: np.random.Generator, zone: str, exclude: str | None = None) -> str:
    cats = [c for c in ZONES[zone] if c != exclude]
    w = np.array([ZONES[zone][c] for c in cats])
    return cats[_draw(rng, w)]


def _arm_side(yaw: float, side: int) -> int:
    """Local y sign pointing to the road centre for an object at ``side`` with ``yaw``."""
    return 1 if -side * math.cos(yaw) >= 0 else -1


def _build(category: str, model: Model, side: int, yaw: float) -> tuple[list[Primitive], float]:
    """Local primitives of one object (appearance from its model) and its footprint radius."""
    return BUILDERS[category](np.random.default_rng(model.seed), _arm_side(yaw, side), **model.variant())


def generate_scene(rng: np.random.Generator, x_range: tuple[float, float] = (1.0, 75.0),
                   shares: ChangeShares | None = None, density: float = 1.0, town: int = 0,
                   reuse: "float | str" = DEFAULT_REUSE, catalogue_seed: int = 0,
                   clutter: bool = True) -> Scene:
    """A random street with object slots over ``x_range`` (metres along the street).

    ``town`` 1 or 2 restricts textures to that town's half of the bank (see
    textures.town); 0 uses all. Objects are models of the town's catalogue of
    ``catalogue_seed`` with probability ``reuse`` (see catalogue.py).
    """
    with textures.town(town):
        cat = catalogue_for(catalogue_seed, town, rng, parse_reuse(reuse))
        return _generate_scene(rng, x_range, shares, density, cat, clutter)


def _regular_positions(rng: np.random.Generator, x_range: tuple[float, float]) -> list[float]:
    spacing = rng.uniform(*LIGHT_SPACING_M)
    x = x_range[0] + rng.uniform(0, spacing)
    out = []
    while x < x_range[1]:
        out.append(float(x))
        x += spacing
    return out


def _generate_scene(rng: np.random.Generator, x_range: tuple[float, float], shares: ChangeShares | None,
                    density: float, cat: StreetCatalogue, with_clutter: bool) -> Scene:
    shares = shares or ChangeShares()
    probs = shares.probabilities()
    layout = sample_layout(rng, x_range)
    slots: list[Slot] = []
    statuses = (UNCHANGED, REMOVED, ADDED, REPLACED)

    def add_slot(category: str, model: Model, zone: str, side: int, x: float, y: float, z: float,
                 yaw: float, local0: list[Primitive], radius: float) -> None:
        status = statuses[_draw(rng, probs)]
        cat0: str | None = category
        cat1: str | None = category
        yaw1, local1, model1 = yaw, local0, model
        if status == ADDED:
            cat0 = None
        elif status == REMOVED:
            cat1 = None
        elif status == REPLACED:  # another category, or another model of the same category
            if rng.random() < 0.5:
                cat1 = _pick_category(rng, zone, category)
                yaw1 = _facing(zone, cat1, side, rng)
            model1 = cat.draw(cat1, rng, exclude=model)
            local1, r1 = _build(cat1, model1, side, yaw1)
            if r1 > radius + 0.6:  # keep it within the slot's footprint
                cat1, yaw1 = category, yaw
                model1 = cat.draw(cat1, rng, exclude=model)
                local1, _ = _build(cat1, model1, side, yaw1)
        p0 = place_object(local0, x, y, z, yaw) if cat0 else []
        p1 = p0 if status == UNCHANGED else (place_object(local1, x, y, z, yaw1) if cat1 else [])
        slots.append(Slot(len(slots) + 1, status, zone, side, x, y, yaw, (cat0, cat1), (p0, p1),
                          (model if cat0 else None, model1 if cat1 else None)))

    for side in (-1, 1):
        lights = _regular_positions(rng, x_range)
        light_model = cat.draw("street_light", rng)
        light_yaw = _facing("curb", "street_light", side, rng)
        light_y = side * (layout.road_half + 0.45)
        for lx in lights:  # the same model at the same offset, every LIGHT_SPACING_M
            local, radius = _build("street_light", light_model, side, light_yaw)
            add_slot("street_light", light_model, "curb", side, lx, light_y, layout.curb_h, light_yaw, local, radius)
        for zone in ZONES:
            x = x_range[0] + rng.uniform(0, ZONE_GAP_M[zone])
            while x < x_range[1]:
                category = _pick_category(rng, zone)
                count, spacing = 1, 0.0
                if category in RUNS:
                    lo, hi, spacing = RUNS[category]
                    count = int(rng.integers(lo, hi + 1))
                y, z = _zone_y(layout, zone, side, rng)
                yaw = _facing(zone, category, side, rng)
                model = cat.draw(category, rng)
                local, radius = _build(category, model, side, yaw)
                span = (x, x + 2 * radius + spacing * (count - 1))
                if zone == "curb":  # keep clear of the street lights
                    hit = [lx for lx in lights if span[0] - 1.0 < lx < span[1] + 1.0]
                    if hit:
                        x = max(hit) + 1.2
                        continue
                x += radius
                for k in range(count):
                    if k and category not in RUNS:
                        yaw = _facing(zone, category, side, rng)
                    if k and cat.reuse <= 0.0:  # no reuse (the v1 benchmark): runs mix designs
                        model = cat.draw(category, rng)
                        local, _ = _build(category, model, side, yaw)
                    add_slot(category, model, zone, side, x, y, z, yaw, local, radius)
                    x += spacing
                x += radius + rng.exponential(ZONE_GAP_M[zone] / density)
    clutter = _clutter(layout, rng, x_range) if with_clutter else []
    return Scene(layout, slots, (sample_lighting(rng), sample_lighting(rng)), x_range, clutter=clutter)


def _clutter(layout: Layout, rng: np.random.Generator, x_range: tuple[float, float]) -> list[Primitive]:
    """Non-annotated things: street trees or hedges, pilasters and awnings on shop fronts."""
    out: list[Primitive] = []
    x0, x1 = x_range[0] - 5.0, x_range[1] + 10.0
    for side, b in zip((1, -1), layout.buildings):
        yf = side * layout.facade_y
        face_yaw = -side * math.pi / 2  # local +x away from the facade, towards the road
        kind = _draw(rng, [0.45, 0.25, 0.3])  # trees, hedges, none
        if kind == 0 and layout.sidewalk > 3.2:
            x = x0 + rng.uniform(0, 10)
            while x < x1:
                out += place_object(tree(rng), x, yf - side * rng.uniform(0.9, 1.2), layout.curb_h, 0.0)
                x += rng.uniform(9, 16)
        for k in range(len(b.heights)):
            ea, eb = float(b.edges[k]), float(b.edges[k + 1])
            if eb < x0 or ea > x1 or b.heights[k] <= 0:
                continue
            if kind == 1 and rng.random() < 0.5 and eb - ea > 4:
                L = (eb - ea) * rng.uniform(0.4, 0.8)
                out += place_object(hedge(rng, L), (ea + eb) / 2, yf - side * 0.45, layout.curb_h, face_yaw)
            if rng.random() < 0.55:  # shop front: pillars at both ends, maybe an awning
                h = min(float(b.heights[k]), rng.uniform(3.2, 4.2))
                tint = b.materials[k].tint
                for xe in (ea + 0.35, eb - 0.35):
                    out += place_object(pilaster(rng, h, tint), xe, yf - side * 0.17, layout.curb_h, face_yaw)
                if rng.random() < 0.4 and eb - ea > 3:
                    out += place_object(awning(rng, eb - ea - 1.2), (ea + eb) / 2, yf, layout.curb_h, face_yaw)
    return out


def category_ids(categories: list[str]) -> np.ndarray:
    return np.array([CATEGORY_IDS[c] for c in categories], dtype=np.int64)
