"""Asset catalogues: the few object models a town and a street reuse.

Real streets repeat things: one street-light model every 25 m, the same stop
sign, identical bollards and cones, a handful of car models in a few paints.
A *model* is a builder seed (plus, for cars, a paint from the town palette): two
objects built from the same model look identical (same shape, size, textures,
tints). Each town has a small catalogue per category, drawn from the town's
textures; each street (location) uses a subset of it. ``reuse`` in [0, 1] is the
probability that an object (or a run of bollards / cones) is a catalogue model
instead of a one-off design, so ``reuse = 0`` gives the v1 benchmark's "every
object is unique".
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# reuse presets of ``objcd synth --reuse``; "paper" is the default, tuned so that
# appearance-only and epipolar-weighted nearest-neighbour matchers sit near the
# paper's NN / ENN baselines (docs/dataset.md)
REUSE_LEVELS: dict[str, float] = {"low": 0.2, "paper": 0.6, "high": 1.0}
DEFAULT_REUSE = "paper"

# models per category in a town, and (min, max) of them a street uses
TOWN_MODELS: dict[str, int] = {
    "traffic_sign": 8, "traffic_light": 3, "street_light": 4, "billboard": 8, "bus_stop": 3,
    "trash_bin": 4, "car": 10, "bench": 3, "bollard": 3, "traffic_cone": 2, "pedestrian": 6,
}
STREET_MODELS: dict[str, tuple[int, int]] = {
    "traffic_sign": (3, 5), "traffic_light": (1, 2), "street_light": (1, 2), "billboard": (3, 6),
    "bus_stop": (1, 1), "trash_bin": (2, 3), "car": (10, 10), "bench": (2, 2), "bollard": (1, 2),
    "traffic_cone": (1, 2), "pedestrian": (6, 6),
}
# car paints of a town: a limited palette dominated by white, black, grey and silver
CAR_PAINTS: list[tuple[tuple[float, float, float], float]] = [
    ((0.9, 0.9, 0.9), 0.3), ((0.1, 0.1, 0.1), 0.22), ((0.5, 0.5, 0.52), 0.18),
    ((0.72, 0.73, 0.75), 0.14), ((0.75, 0.1, 0.1), 0.09), ((0.12, 0.2, 0.55), 0.07),
]
_TOWN_KEY = 0x70C47  # SeedSequence key of a town's catalogue


def parse_reuse(value: "str | float") -> float:
    """A reuse level: a preset name (low, paper, high) or a number in [0, 1]."""
    if isinstance(value, str):
        if value in REUSE_LEVELS:
            return REUSE_LEVELS[value]
        try:
            value = float(value)
        except ValueError:
            raise ValueError(f"--reuse must be low, paper, high or a number in [0, 1], got {value!r}") from None
    v = float(value)
    if not 0.0 <= v <= 1.0:
        raise ValueError(f"--reuse must be low, paper, high or a number in [0, 1], got {value!r}")
    return v


@dataclass(frozen=True)
class Model:
    """One reusable object design: builder seed and optional variant (car paint)."""

    seed: int
    paint: tuple[float, float, float] | None = None

    def variant(self) -> dict:
        return {} if self.paint is None else {"paint": self.paint}


def town_catalogue(seed: int, town: int) -> dict[str, list[Model]]:
    """The models of every category of a town (the same for all its streets)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _TOWN_KEY, int(town)]))
    paints = [p for p, _ in CAR_PAINTS]
    w = np.array([q for _, q in CAR_PAINTS])
    out: dict[str, list[Model]] = {}
    for cat, n in TOWN_MODELS.items():
        seeds = [int(s) for s in rng.integers(2**62, size=n)]
        if cat == "car":
            out[cat] = [Model(s, paints[int(rng.choice(len(paints), p=w / w.sum()))]) for s in seeds]
        else:
            out[cat] = [Model(s) for s in seeds]
    return out


@dataclass
class StreetCatalogue:
    """The models one street uses, and how often objects reuse them."""

    models: dict[str, list[Model]]
    town_models: dict[str, list[Model]]
    reuse: float
    weights: dict[str, np.ndarray] = field(default_factory=dict)

    def draw(self, category: str, rng: np.random.Generator, exclude: Model | None = None) -> Model:
        """A model for a new object: from the street's catalogue with probability ``reuse``.

        ``exclude`` (a replaced object's old model) is never returned.
        """
        r = rng.random()
        seed = int(rng.integers(2**62))
        if r >= self.reuse:
            return Model(seed)  # a one-off design
        cands = [m for m in self.models.get(category, []) if m != exclude]
        w = self.weights.get(category)
        if not cands:
            cands = [m for m in self.town_models.get(category, []) if m != exclude]
            w = None
        if not cands:
            return Model(seed)
        if w is not None and len(cands) == len(w):
            p = w / w.sum()
            return cands[int(min(np.searchsorted(np.cumsum(p), rng.random(), side="right"), len(p) - 1))]
        return cands[int(rng.integers(len(cands)))]


def street_catalogue(town_models: dict[str, list[Model]], rng: np.random.Generator,
                     reuse: float) -> StreetCatalogue:
    """A street's subset of the town catalogue (one main model per category dominates)."""
    models, weights = {}, {}
    for cat, (lo, hi) in STREET_MODELS.items():
        pool = town_models.get(cat, [])
        k = min(len(pool), int(rng.integers(lo, hi + 1)))
        idx = rng.permutation(len(pool))[:k]
        models[cat] = [pool[i] for i in idx]
        # a Zipf-like use: the first model is the street's standard one
        weights[cat] = 1.0 / (1.0 + np.arange(k))
    return StreetCatalogue(models, town_models, reuse, weights)


def catalogue_for(seed: int, town: int, rng: np.random.Generator, reuse: float) -> StreetCatalogue:
    """Town catalogue of (seed, town), then the street's subset (textures are picked at build time)."""
    return street_catalogue(town_catalogue(seed, town), rng, reuse)
