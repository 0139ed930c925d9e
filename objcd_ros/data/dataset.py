"""The on-disk OBJCD pair format (see docs/dataset.md): writer and loader.

A dataset is a folder with ``dataset.json`` (format name, version, category
list, optional generator settings), ``pairs.jsonl`` (one JSON object per pair)
and the PNG files the records name (images, 16-bit instance maps, 8-bit change
masks, optional 16-bit depth in millimetres).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

import cv2
import numpy as np

from ..imageio import read_image
from .categories import CATEGORIES
from .sample import PairSample

FORMAT_NAME = "objcd-pairs"
FORMAT_VERSION = 2  # 2 adds per-object "reason" and per-view "ignore"; version 1 is still read
READ_VERSIONS = (1, 2)
META_FILE = "dataset.json"
INDEX_FILE = "pairs.jsonl"
_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1]
# noisy photos barely compress: Huffman-only with the SUB filter is ~2x faster than zlib level 1
_PNG_PHOTO = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
              cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img, _PNG_PHOTO if img.ndim == 3 else _PNG):
        raise OSError(f"cannot write {path}")


def _round(a: np.ndarray, nd: int = 6) -> list:
    return np.round(np.asarray(a, dtype=np.float64), nd).tolist()


class DatasetWriter:
    """Write pair samples into a dataset folder (use as a context manager)."""

    def __init__(self, root: str | Path, categories: Sequence[str] = CATEGORIES,
                 generator: Optional[dict[str, Any]] = None, with_depth: bool = False,
                 overwrite: bool = False) -> None:
        self.root = Path(root)
        if (self.root / INDEX_FILE).exists() and not overwrite:
            raise FileExistsError(f"{self.root / INDEX_FILE} exists; choose another --out or pass --overwrite")
        for sub in ("images", "instances", "changes") + (("depth",) if with_depth else ()):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self.categories = tuple(categories)
        self.with_depth = with_depth
        meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "categories": list(self.categories),
                "view0": "map keyframe (epoch t0)", "view1": "live frame (epoch t1)",
                "generator": generator}
        (self.root / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
        self._index = open(self.root / INDEX_FILE, "w")
        self.count = 0
        self._last_view0: Optional[tuple[PairSample, dict]] = None  # sets of a location share view 0

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if not self._index.closed:
            self._index.close()

    def write(self, s: PairSample) -> dict:
        """Write one sample's files and its index line; returns the record."""
        views = []
        for v in (0, 1):
            if v == 0 and self._shares_view0(s):
                rec = dict(self._last_view0[1])  # same files; the reasons depend on view 1
                rec["objects"] = self._objects(s, v)
                views.append(rec)
                continue
            img = getattr(s, f"image{v}")
            stem = f"{s.pair_id}_{v}"
            rec: dict[str, Any] = {"image": f"images/{stem}.png", "size": [int(img.shape[1]), int(img.shape[0])],
                                   "K": _round(getattr(s, f"K{v}")), "epoch": f"t{v}"}
            _write_png(self.root / rec["image"], img)
            inst = getattr(s, f"instances{v}")
            if inst is not None:
                rec["instances"] = f"instances/{stem}.png"
                _write_png(self.root / rec["instances"], inst.astype(np.uint16))
            cm = getattr(s, f"change_mask{v}")
            if cm is not None:
                rec["change_mask"] = f"changes/{stem}.png"
                _write_png(self.root / rec["change_mask"], cm.astype(np.uint8) * 255)
            depth = getattr(s, f"depth{v}")
            if self.with_depth and depth is not None:
                rec["depth"] = f"depth/{stem}.png"
                mm = np.round(depth * 1000.0)
                _write_png(self.root / rec["depth"], np.where(mm <= 65535, mm, 0).astype(np.uint16))
            rec["objects"] = self._objects(s, v)
            ign = getattr(s, f"ignore{v}")
            if ign is not None:
                iids, iar = getattr(s, f"ignore_ids{v}"), s.meta.get(f"ignore_areas{v}")
                rec["ignore"] = []
                for i, box in enumerate(ign):
                    g: dict[str, Any] = {"box": _round(box, 2)}
                    if iids is not None:
                        g["id"] = int(iids[i])
                    if iar is not None:
                        g["area"] = int(iar[i])
                    rec["ignore"].append(g)
            views.append(rec)
            if v == 0:
                self._last_view0 = (s, rec)
        record: dict[str, Any] = {"id": s.pair_id, "scene": s.scene_id, "set": s.set_id, "views": views,
                                  "matches": s.matches.astype(int).tolist(),
                                  "T_0to1": None if s.T_0to1 is None else _round(s.T_0to1, 9),
                                  "F": None if s.F is None else _round(s.F, 12)}
        for key in ("pose_offset", "lighting"):
            if key in s.meta:
                record[key] = s.meta[key]
        self._index.write(json.dumps(record, separators=(",", ":")) + "\n")
        self._index.flush()
        self.count += 1
        return record


    @staticmethod
    def _objects(s: PairSample, v: int) -> list[dict]:
        ids = getattr(s, f"ids{v}")
        areas = s.meta.get(f"areas{v}")
        kinds = s.meta.get(f"change{v}")
        reasons = getattr(s, f"reasons{v}")
        objs = []
        for i, (box, lab, ch) in enumerate(zip(getattr(s, f"boxes{v}"), getattr(s, f"labels{v}"),
                                               getattr(s, f"changed{v}"))):
            o: dict[str, Any] = {"category": s.categories[int(lab)] if s.categories else CATEGORIES[int(lab)],
                                 "box": _round(box, 2), "changed": bool(ch)}
            if ids is not None:
                o["id"] = int(ids[i])
            if areas is not None:
                o["area"] = int(areas[i])
            if kinds is not None:
                o["change"] = kinds[i]
            if reasons is not None and reasons[i]:
                o["reason"] = reasons[i]
            objs.append(o)
        return objs

    def _shares_view0(self, s: PairSample) -> bool:
        """True when s's view 0 is the previous sample's (same render): reuse its files."""
        if self._last_view0 is None:
            return False
        p = self._last_view0[0]
        return (p.image0 is s.image0 and p.instances0 is s.instances0 and p.depth0 is s.depth0
                and np.array_equal(p.boxes0, s.boxes0) and np.array_equal(p.changed0, s.changed0)
                and (p.change_mask0 is None) == (s.change_mask0 is None)
                and (s.change_mask0 is None or np.array_equal(p.change_mask0, s.change_mask0)))


def read_meta(root: str | Path) -> dict:
    """dataset.json of a dataset (defaults to the built-in categories if absent)."""
    p = Path(root) / META_FILE
    if not p.exists():
        return {"format": FORMAT_NAME, "version": 1, "categories": list(CATEGORIES)}  # no reasons known
    return json.loads(p.read_text())


def record_to_sample(root: Path, rec: dict, categories: Sequence[str], load_depth: bool = True,
                     version: int = FORMAT_VERSION) -> PairSample:
    """Build a PairSample from one index record (files read from ``root``)."""
    cat_ids = {c: i for i, c in enumerate(categories)}
    fields: dict[str, Any] = {}
    # reasons are known for version-2 data (an object without one is matched)
    with_reasons = version >= 2 or any("reason" in o for view in rec["views"] for o in view.get("objects", []))
    for v, view in enumerate(rec["views"]):
        img = read_image(root / view["image"], cv2.IMREAD_COLOR)
        objs = view.get("objects", [])
        fields[f"image{v}"] = img
        fields[f"boxes{v}"] = np.array([o["box"] for o in objs], dtype=np.float32).reshape(-1, 4)
        fields[f"labels{v}"] = np.array([cat_ids[o["category"]] for o in objs], dtype=np.int64)
        fields[f"changed{v}"] = np.array([bool(o.get("changed", False)) for o in objs], dtype=bool)
        fields[f"ids{v}"] = np.array([int(o.get("id", -1)) for o in objs], dtype=np.int64)
        fields[f"K{v}"] = np.array(view["K"], dtype=np.float64)
        if view.get("instances"):
            fields[f"instances{v}"] = read_image(root / view["instances"], cv2.IMREAD_UNCHANGED).astype(np.int32)
        if view.get("change_mask"):
            fields[f"change_mask{v}"] = read_image(root / view["change_mask"], cv2.IMREAD_UNCHANGED) > 0
        if load_depth and view.get("depth"):
            fields[f"depth{v}"] = read_image(root / view["depth"], cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
        if with_reasons:
            fields[f"reasons{v}"] = tuple(str(o.get("reason", "")) for o in objs)
        if "ignore" in view:
            ign = view["ignore"] or []
            fields[f"ignore{v}"] = np.array([g["box"] for g in ign], dtype=np.float32).reshape(-1, 4)
            fields[f"ignore_ids{v}"] = np.array([int(g.get("id", -1)) for g in ign], dtype=np.int64)
    T = rec.get("T_0to1")
    F = rec.get("F")
    meta = {k: rec[k] for k in ("pose_offset", "lighting") if k in rec}
    return PairSample(pair_id=str(rec["id"]), matches=np.array(rec.get("matches", []), dtype=np.int64).reshape(-1, 2),
                      T_0to1=None if T is None else np.array(T, dtype=np.float64),
                      F=None if F is None else np.array(F, dtype=np.float64),
                      set_id=rec.get("set"), scene_id=rec.get("scene"), categories=tuple(categories),
                      meta=meta, **fields)


class Dataset:
    """A dataset folder: ``len``, indexing and iteration yield PairSample objects."""

    def __init__(self, root: str | Path, load_depth: bool = True) -> None:
        self.root = Path(root)
        index = self.root / INDEX_FILE
        if not index.exists():
            raise FileNotFoundError(f"{index} not found (is {self.root} a dataset? run `objcd validate`)")
        self.meta = read_meta(self.root)
        self.version = int(self.meta.get("version", 1)) if isinstance(self.meta.get("version", 1), int) else 1
        self.categories: tuple[str, ...] = tuple(self.meta.get("categories", CATEGORIES))
        self.records = [json.loads(line) for line in index.read_text().splitlines() if line.strip()]
        self.load_depth = load_depth

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> PairSample:
        return record_to_sample(self.root, self.records[i], self.categories, self.load_depth, self.version)

    def __iter__(self) -> Iterator[PairSample]:
        for i in range(len(self)):
            yield self[i]

    def select(self, sets: Optional[Sequence[int]] = None) -> list[int]:
        """Indices of the records in the given viewpoint sets (all when None)."""
        return [i for i, r in enumerate(self.records) if sets is None or r.get("set") in sets]


def load_dataset(root: str | Path, load_depth: bool = True) -> Dataset:
    """Open a dataset folder (run ``objcd validate DIR`` first for readable errors)."""
    return Dataset(root, load_depth)
