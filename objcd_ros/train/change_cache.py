"""RoI features of ground-truth matched pairs from a frozen detector, cached for the change head.

With ``train_detector: false`` every training step of ``objcd train`` runs the whole
backbone again for a head that only reads 7x7 RoI features of the matched objects.
Here each image goes through the backbone once: per ground-truth object its RoI
features O (C, 7, 7) and its pixels (3, P, P) are pooled for the exact box and for
``jitter_variants`` jittered copies (the ``train_box_jitter`` noise of training),
and stored in float16 safetensors chunks, with a table of the matched pairs
(rows of both views, changed, same category, viewpoint set). ``change_head.py``
trains the change network on it with a balanced sampler.
"""
from __future__ import annotations

import json
import sys
from collections import OrderedDict
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

PIXELS = 16  # side of the cached pixel RoI
PIXELS_LARGE = 32  # side of the second, larger cached pixel RoI (``pixels32``)
PAIR_COLUMNS = ("row0", "row1", "changed", "same_category", "set", "label0", "label1", "pair")


def photometric(x: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """A lighting change of a 3xHxW [0, 1] image: gamma in [0.6, 1.6], gain in [0.6, 1.4],
    per-channel colour cast of up to 12 %, a horizontal brightness ramp of up to +-20 %."""
    gamma = float(np.exp(rng.uniform(np.log(0.6), np.log(1.6))))
    gain = rng.uniform(0.6, 1.4) * (1.0 + rng.uniform(-0.12, 0.12, 3))
    W = x.shape[-1]
    ramp = 1.0 + rng.uniform(-0.2, 0.2) * torch.linspace(-1.0, 1.0, W)
    y = x.clamp_min(0).pow(gamma) * torch.as_tensor(gain, dtype=x.dtype)[:, None, None] * ramp[None, None, :]
    return y.clamp(0.0, 1.0)


@torch.no_grad()
def image_objects(model, image: np.ndarray, boxes: np.ndarray, variants: int, sigma: float,
                  rng: np.random.Generator, photo: int = 0) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(O, pixels, pixels32) of every box, variant-major: rows ``v * N + k`` for variant v (0 = exact box,
    1 .. variants-1 jittered boxes, then ``photo`` variants: the exact box on a ``photometric`` copy of the
    image, which costs one more backbone pass each)."""
    from ..model.change_net import roi_pixels
    from ..model.objcdnet import image_to_tensor, jitter_boxes

    x = image_to_tensor(image)
    dpass = model.detector([x], detect=False)
    b0 = torch.as_tensor(np.asarray(boxes, np.float32)).reshape(-1, 4)
    Os, Ps, Ls = [], [], []
    for v in range(variants):
        b = b0 if v == 0 else jitter_boxes(b0.float(), tuple(x.shape[-2:]), sigma, rng)
        Os.append(model.detector.roi_features(dpass, 0, b))
        Ps.append(roi_pixels(x, b, PIXELS))
        Ls.append(roi_pixels(x, b, PIXELS_LARGE))
    for _ in range(photo):
        y = photometric(x, rng)
        Os.append(model.detector.roi_features(model.detector([y], detect=False), 0, b0))
        Ps.append(roi_pixels(y, b0, PIXELS))
        Ls.append(roi_pixels(y, b0, PIXELS_LARGE))
    return torch.cat(Os), torch.cat(Ps), torch.cat(Ls)


def _pairs_of(ds, limit: Optional[int]) -> List[int]:
    n = len(ds) if limit is None else min(limit, len(ds))
    return list(range(n))


def build_cache(weights: Path, data: Path, out: Path, variants: int = 1, sigma: float = 0.05,
                limit: Optional[int] = None, chunk_pairs: int = 100, seed: int = 0,
                progress: bool = True, photo: int = 0) -> Path:
    """Write ``out/chunk-NNNN.safetensors`` (O, pixels, pairs) for the pairs of ``data``;
    chunks already written are kept (an interrupted build continues where it stopped)."""
    from safetensors.torch import save_file
    from tqdm import tqdm

    from ..data.dataset import load_dataset
    from ..model.weights import load

    model = load(weights).eval()
    ds = load_dataset(data, load_depth=False)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"weights": str(weights), "data": str(data), "variants": variants, "photo": photo, "sigma": sigma,
            "seed": seed}
    have = json.loads((out / "cache.json").read_text()) if (out / "cache.json").is_file() else None
    if have is not None and any(have.get(k, 0) != meta[k] for k in ("variants", "photo", "sigma")):
        raise ValueError(f"{out} holds a cache of variants={have.get('variants')} photo={have.get('photo', 0)} "
                         f"sigma={have.get('sigma')}, not variants={variants} photo={photo} sigma={sigma}: "
                         f"choose another folder")
    (out / "cache.json").write_text(json.dumps(meta, indent=1) + "\n")
    idx = _pairs_of(ds, limit)
    for c0 in tqdm(range(0, len(idx), chunk_pairs), desc="cache", unit="chunk", disable=not progress,
                   file=sys.stderr):
        path = out / f"chunk-{c0 // chunk_pairs:04d}.safetensors"
        if path.is_file():
            continue
        rng = np.random.default_rng([seed, c0])
        tensors = _chunk(model, ds, idx[c0:c0 + chunk_pairs], variants, sigma, rng, photo)
        tmp = path.with_suffix(".tmp")
        save_file(tensors, str(tmp), metadata={"variants": str(variants), "photo": str(photo)})
        tmp.replace(path)
    return out


def _chunk(model, ds, pairs: List[int], variants: int, sigma: float, rng, photo: int = 0
           ) -> Dict[str, torch.Tensor]:
    """One chunk: the objects of every image the pairs use (each image once) and the pair table."""
    images: "OrderedDict[str, Tuple[int, int]]" = OrderedDict()  # image path -> (first row, objects)
    Os, Ps, Ls, table = [], [], [], []
    total = variants + photo
    rows = 0
    for i in pairs:
        s, rec = ds[i], ds.records[i]
        base = []
        for v, (img, boxes) in enumerate(((s.image0, s.boxes0), (s.image1, s.boxes1))):
            key = rec["views"][v]["image"]
            if key not in images:
                O, P, L = image_objects(model, img, boxes, variants, sigma, rng, photo)
                Os.append(O.half())
                Ps.append(P.half())
                Ls.append(L.half())
                images[key] = (rows, len(boxes))
                rows += O.shape[0]
            base.append(images[key])
        if not len(s.matches):
            continue
        a, b = s.matches[:, 0], s.matches[:, 1]
        changed = np.asarray(s.changed0, bool)[a] | np.asarray(s.changed1, bool)[b]
        for k in range(len(a)):
            table.append((base[0][0] + a[k], base[1][0] + b[k], changed[k], s.labels0[a[k]] == s.labels1[b[k]],
                          s.set_id or 0, s.labels0[a[k]], s.labels1[b[k]], i))
    t = torch.as_tensor(np.asarray(table, np.int64).reshape(-1, len(PAIR_COLUMNS)))
    # variant v of the object at row r lies at r + v * (objects of its image): store that stride
    strides = torch.zeros(rows, dtype=torch.int64)
    for first, n in images.values():
        strides[first:first + n * total] = n
    return {"O": torch.cat(Os), "pixels": torch.cat(Ps), "pixels32": torch.cat(Ls), "pairs": t, "stride": strides}


class ChangeCache:
    """All chunks of one or more cache folders in memory: ``O`` (R, C, 7, 7), the pixel patches
    (16 px, or with ``pixels32`` the 32 px ones of caches built since they were added) and the
    pair table. Per object ``variants`` box variants (0 = exact), then ``photo`` photometric
    variants; joined caches must agree on both."""

    def __init__(self, root: Union[Path, Sequence[Path]], pixels32: bool = False) -> None:
        from safetensors import safe_open

        roots = [Path(root)] if isinstance(root, (str, Path)) else [Path(r) for r in root]
        Os, Ps, Ls, Ts, Ss = [], [], [], [], []
        off, kinds = 0, set()
        for r in roots:
            files = sorted(r.glob("chunk-*.safetensors"))
            if not files:
                raise FileNotFoundError(f"{r}: no cached chunks (run build_cache first)")
            meta = json.loads((r / "cache.json").read_text())
            kinds.add((int(meta["variants"]), int(meta.get("photo", 0))))
            for f in files:
                with safe_open(str(f), framework="pt") as h:
                    names = set(h.keys()) - ({"pixels"} if pixels32 else {"pixels32"})
                    d = {k: h.get_tensor(k) for k in names}
                t = d["pairs"].clone()
                t[:, :2] += off
                Os.append(d["O"])
                Ps.append(d.get("pixels"))
                Ls.append(d.get("pixels32"))
                Ts.append(t)
                Ss.append(d["stride"])
                off += d["O"].shape[0]
        if len(kinds) != 1:
            raise ValueError(f"caches {[str(r) for r in roots]} differ in (variants, photo): {sorted(kinds)}")
        self.variants, self.photo = kinds.pop()
        self.O, self.stride = torch.cat(Os), torch.cat(Ss)
        self.pixels = None if pixels32 else torch.cat(Ps)
        if pixels32 and any(x is None for x in Ls):
            raise ValueError(f"{[str(r) for r in roots]}: a cache without 32 px pixel patches (built before them)")
        self.pixels32 = torch.cat(Ls) if pixels32 else None
        self.pairs = torch.cat(Ts)
        col = {c: k for k, c in enumerate(PAIR_COLUMNS)}
        self.changed = self.pairs[:, col["changed"]].bool()
        self.same_category = self.pairs[:, col["same_category"]].bool()
        self.set_id = self.pairs[:, col["set"]]
        self.pixel_size = PIXELS_LARGE if pixels32 else PIXELS

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    def batch(self, idx: torch.Tensor, variant0: Optional[torch.Tensor] = None,
              variant1: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, ...]:
        """(O1, O2, pixels1, pixels2, changed) of pairs ``idx`` (float32), at the given variants;
        the pixels at ``pixel_size`` (32 when the cache was loaded with ``pixels32``, else 16)."""
        r0, r1 = self.pairs[idx, 0], self.pairs[idx, 1]
        if variant0 is not None:
            r0 = r0 + variant0 * self.stride[r0]
        if variant1 is not None:
            r1 = r1 + variant1 * self.stride[r1]
        P = self.pixels if self.pixel_size == PIXELS else self.pixels32
        return (self.O[r0].float(), self.O[r1].float(), P[r0].float(), P[r1].float(), self.changed[idx])


def balanced_draw(pos: torch.Tensor, neg: torch.Tensor, hard: Optional[torch.Tensor], batch: int, share: float,
                  g: torch.Generator) -> torch.Tensor:
    """Half changed (``pos``), half unchanged pair indices, drawn with replacement; ``share`` of the
    unchanged half from ``hard`` (e.g. the highest-scoring unchanged pairs) when given."""
    h = batch // 2
    k = int(round((batch - h) * share)) if hard is not None and len(hard) else 0
    parts = [pos[torch.randint(len(pos), (h,), generator=g)],
             neg[torch.randint(len(neg), (batch - h - k,), generator=g)]]
    if k:
        parts.append(hard[torch.randint(len(hard), (k,), generator=g)])
    return torch.cat(parts)


def iterate_balanced(cache: ChangeCache, batch: int, seed: int) -> Iterator[torch.Tensor]:
    """Endless batches of pair indices, half changed and half unchanged (drawn with replacement)."""
    g = torch.Generator().manual_seed(seed)
    pos = self_nonzero(cache.changed)
    neg = self_nonzero(~cache.changed)
    if not len(pos) or not len(neg):
        raise ValueError("the cache needs both changed and unchanged matched pairs")
    while True:
        yield balanced_draw(pos, neg, None, batch, 0.0, g)


def self_nonzero(mask: torch.Tensor) -> torch.Tensor:
    return mask.nonzero().flatten()
