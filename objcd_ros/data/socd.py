"""The authors' SOCD / CARLA-OBJCD annotation format (Doi et al., Remote Sensing 2022) -> ours.

Their layout (the dataset tools' ``CarlaObjcdDataset`` reads it this way):

    ROOT/annotations/{train,val,test}{1..4}.json   {"images": [old, new, old, new, ...]}
    ROOT/<image path>                              each entry's "path", relative to ROOT
    ROOT/instmasks/<image folder>/<stem, rgb->inst>_processed.png   RGB-coded instance ids (optional)

Entries 2k (old, epoch t0) and 2k+1 (new, t1) share a ``pair_id``; their ``annotations``
lists are aligned: position i of both lists is one physical object (same ``match_id``),
with ``bbox`` [x, y, w, h], ``category_id`` a CARLA semantic tag (1 building, 5 pole,
10 car, 12 traffic sign; other tags are not objects), ``match`` (seen in both views),
``is_changed`` and ``id`` (its value in the instance mask, R*65536 + G*256 + B). An
all-zero box means "not in this view". Their loader keeps a test/val pair when either
view has an object, a train pair when both have; so do we, so pair k of our import is
item k of theirs and image ids 2k / 2k+1 are theirs (``objcd eval --export-socd``).

Mapping onto our format (docs/dataset.md): view 0 = old = map keyframe, view 1 = new =
live; a matched pair is one of ``matches`` (changed when both say is_changed, as their
loader does); an unmatched changed object is ``removed`` (view 0) / ``added`` (view 1), an
unmatched unchanged one ``out_of_view``. K comes from the CARLA camera's field of view
(``fov_deg``, 90 by default); poses are unknown (null) and F is estimated from the images
(RootSIFT + PoseLib, null where that fails). Instance masks become our
16-bit instance maps and change masks, per view, when present and consistent with the boxes.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

#: CARLA semantic tag -> our category name (their LABELS; COCO category ids 1..4 in their evaluator)
CARLA_TAGS: Dict[int, str] = {1: "building", 5: "pole", 10: "car", 12: "traffic_sign"}
SOCD_CATEGORIES: Tuple[str, ...] = ("building", "pole", "car", "traffic_sign")
SPLITS = ("train", "val", "test")
MAX_ANNOTATION_BYTES = 2 << 30  # refuse bigger annotation files before parsing them
MAX_OBJECTS = 20000  # annotations per image
MAX_ID = 65535  # our instance maps are 16-bit


@dataclass
class ImportStats:
    pairs_read: int = 0
    pairs_kept: int = 0
    pairs_without_objects: int = 0
    objects: Counter = field(default_factory=Counter)  # "view0", "view1", "matched", "changed"
    skipped: Counter = field(default_factory=Counter)  # reason -> count of annotation entries
    masks: Counter = field(default_factory=Counter)  # "written", "absent", "inconsistent"
    f: Counter = field(default_factory=Counter)  # "estimated", "failed", "not estimated"

    def lines(self) -> List[str]:
        out = [f"pairs: {self.pairs_read} read, {self.pairs_kept} kept, {self.pairs_without_objects} without "
               f"objects of {', '.join(SOCD_CATEGORIES)} (dropped, as the authors' loader does)",
               "objects: " + ", ".join(f"{k} {v}" for k, v in sorted(self.objects.items()))]
        if self.skipped:
            out.append("annotation entries not imported: " + ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())))
        out.append("instance masks: " + (", ".join(f"{k} {v}" for k, v in sorted(self.masks.items())) or "none"))
        out.append("F (estimated from the images; SOCD has no poses): "
                   + ", ".join(f"{k} {v}" for k, v in sorted(self.f.items())))
        if self.f.get("failed") or self.f.get("not estimated"):
            out.append("note: objcd train needs F for every pair (pairs without one stop it); objcd eval "
                       "works without")
        return out


def _box(a: Any, where: str) -> Optional[List[float]]:
    """[x, y, w, h] -> None for all zeros ("not in this view"), else the list; ValueError if malformed."""
    b = a.get("bbox") if isinstance(a, dict) else None
    if not (isinstance(b, list) and len(b) == 4 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                         for v in b)):
        raise ValueError(f"{where}: bbox must be [x, y, w, h] numbers, got {b!r}")
    if not all(math.isfinite(v) for v in b):
        raise ValueError(f"{where}: bbox {b} is not finite")
    return None if all(v == 0 for v in b) else [float(v) for v in b]


def read_split(root: Path, split: str, viewpoint: int) -> Tuple[Path, List[Tuple[dict, dict]]]:
    """(annotation file, [(old entry, new entry)]) of one split and viewpoint set, checked."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    path = Path(root) / "annotations" / f"{split}{viewpoint}.json"
    if not path.is_file():
        raise FileNotFoundError(f"SOCD annotation file not found: {path}")
    if path.stat().st_size > MAX_ANNOTATION_BYTES:
        raise ValueError(f"{path}: larger than {MAX_ANNOTATION_BYTES >> 30} GiB; not an annotation file")
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    images = data.get("images") if isinstance(data, dict) else None
    if not isinstance(images, list):
        raise ValueError(f"{path}: expected an object with an \"images\" list")
    if len(images) % 2:
        raise ValueError(f"{path}: {len(images)} image entries; old and new entries must alternate in pairs")
    pairs = []
    for k in range(0, len(images), 2):
        old, new = images[k], images[k + 1]
        for e, i in ((old, k), (new, k + 1)):
            if not (isinstance(e, dict) and isinstance(e.get("path"), str) and isinstance(e.get("annotations"), list)):
                raise ValueError(f"{path}: images[{i}] needs \"path\" and an \"annotations\" list")
            if len(e["annotations"]) > MAX_OBJECTS:
                raise ValueError(f"{path}: images[{i}] has {len(e['annotations'])} annotations (> {MAX_OBJECTS})")
        if old.get("pair_id") != new.get("pair_id"):
            raise ValueError(f"{path}: images[{k}] and images[{k + 1}] have pair ids {old.get('pair_id')!r} and "
                             f"{new.get('pair_id')!r}; old and new entries of a pair must alternate")
        if len(old["annotations"]) != len(new["annotations"]):
            raise ValueError(f"{path}: pair {old.get('pair_id')!r}: {len(old['annotations'])} old and "
                             f"{len(new['annotations'])} new annotations (the lists must be aligned)")
        pairs.append((old, new))
    return path, pairs


def _has_object(entry: dict, where: str) -> bool:
    return any(_box(a, where) is not None and a.get("category_id") in CARLA_TAGS for a in entry["annotations"])


def _instance_path(root: Path, image_path: str) -> Path:
    p = Path(image_path)
    return root / "instmasks" / p.parent.name / (p.stem.replace("rgb", "inst") + "_processed.png")


def _read_ids(path: Path, shape: Tuple[int, int]) -> Optional[np.ndarray]:
    """(H, W) int64 instance ids of an RGB-coded mask (None when absent or of another size)."""
    import cv2

    from ..imageio import read_image

    if not path.is_file():
        return None
    bgr = read_image(path, cv2.IMREAD_COLOR).astype(np.int64)
    if bgr.shape[:2] != shape:
        return None
    return bgr[:, :, 2] * 65536 + bgr[:, :, 1] * 256 + bgr[:, :, 0]


def _intrinsics(w: int, h: int, fov_deg: float) -> List[List[float]]:
    f = w / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    f = round(f, 6)
    return [[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]]


def _xyxy(b: List[float], w: int, h: int) -> Optional[List[float]]:
    x1, y1 = max(0.0, b[0]), max(0.0, b[1])
    x2, y2 = min(float(w), b[0] + b[2]), min(float(h), b[1] + b[3])
    return [round(x1, 2), round(y1, 2), round(x2, 2), round(y2, 2)] if x2 > x1 and y2 > y1 else None


def convert_pair(old: dict, new: dict, sizes: Sequence[Tuple[int, int]], stats: ImportStats,
                 where: str) -> Tuple[List[List[dict]], List[List[int]]]:
    """(objects of view 0 and 1, matches) of one SOCD pair; ``sizes`` [(w, h)] of both images."""
    views: List[List[dict]] = [[], []]
    matches: List[List[int]] = []
    n = len(old["annotations"])
    for k, (a0, a1) in enumerate(zip(old["annotations"], new["annotations"])):
        w = f"{where} annotation {k}"
        if a0.get("match_id") != a1.get("match_id"):
            raise ValueError(f"{w}: match_id {a0.get('match_id')!r} (old) != {a1.get('match_id')!r} (new); the "
                             f"old and new lists must be aligned")
        boxes = [_box(a0, w), _box(a1, w)]
        known = [a0.get("category_id") in CARLA_TAGS, a1.get("category_id") in CARLA_TAGS]
        for v in (0, 1):
            if boxes[v] is None:
                continue
            if not known[v]:
                stats.skipped["unknown_category"] += 1
                boxes[v] = None
                continue
            xyxy = _xyxy(boxes[v], *sizes[v])
            if xyxy is None:
                stats.skipped["empty_box"] += 1
            boxes[v] = xyxy
        if boxes[0] is None and boxes[1] is None:
            continue
        anns = (a0, a1)
        matched = bool(a0.get("match")) and bool(a1.get("match"))
        if matched and (boxes[0] is None or boxes[1] is None):
            stats.skipped["matched_side_not_visible"] += 1
            matched = False
        changed = [bool(a0.get("is_changed")) and bool(a1.get("is_changed"))] * 2 if matched else \
            [bool(a0.get("is_changed")), bool(a1.get("is_changed"))]
        idx = []
        for v in (0, 1):
            if boxes[v] is None:
                idx.append(-1)
                continue
            oid = k + 1 if (v == 0 or matched or boxes[0] is None) else k + 1 + n
            if oid > MAX_ID:
                raise ValueError(f"{w}: more objects in one pair than 16-bit instance ids allow")
            cat = CARLA_TAGS[int(anns[v]["category_id"])]
            o: Dict[str, Any] = {"category": cat, "box": boxes[v], "changed": changed[v], "id": oid,
                                 "socd_id": anns[v].get("id")}
            if not matched:
                o["reason"] = ("removed" if v == 0 else "added") if changed[v] else "out_of_view"
            idx.append(len(views[v]))
            views[v].append(o)
            stats.objects[f"view{v}"] += 1
            stats.objects["changed"] += int(changed[v])
        if matched:
            matches.append(idx)
            stats.objects["matched"] += 1
    return views, matches


def _masks(root: Path, out: Path, entry: dict, objs: List[dict], shape: Tuple[int, int], stem: str,
           stats: ImportStats) -> Dict[str, str]:
    """Write our instance map and change mask of one view from their instance mask (if usable)."""
    import cv2

    ids = _read_ids(_instance_path(root, entry["path"]), shape)
    if ids is None:
        stats.masks["absent"] += 1
        return {}
    inst = np.zeros(shape, np.uint16)
    for o in objs:
        sel = ids == int(o["socd_id"]) if isinstance(o.get("socd_id"), int) else None
        if sel is None or not sel.any():
            stats.masks["inconsistent"] += 1
            return {}
        ys, xs = np.nonzero(sel)
        mb = [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
        if max(abs(a - b) for a, b in zip(mb, o["box"])) > 1.0:  # the validator's box tolerance
            stats.masks["inconsistent"] += 1
            return {}
        inst[sel] = o["id"]
    changed = np.isin(inst, [o["id"] for o in objs if o["changed"]])
    rel = {"instances": f"instances/{stem}.png", "change_mask": f"changes/{stem}.png"}
    for key, img in (("instances", inst), ("change_mask", changed.astype(np.uint8) * 255)):
        if not cv2.imwrite(str(out / rel[key]), img):
            raise OSError(f"cannot write {out / rel[key]}")
    stats.masks["written"] += 1
    return rel


def _estimate_F(images: Sequence[np.ndarray], stats: ImportStats) -> Optional[List[List[float]]]:
    """F (x_new^T F x_old = 0, unit Frobenius norm) estimated from the two images, or None."""
    from ..geometry import estimate_fundamental

    est = estimate_fundamental(images[0], images[1])
    if not est.ok:
        stats.f["failed"] += 1
        return None
    F = np.asarray(est.F, np.float64)
    stats.f["estimated"] += 1
    return np.round(F / np.linalg.norm(F), 12).tolist()


def _place_image(src: Path, dst: Path, link: bool) -> None:
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    if link:
        os.symlink(src.resolve(), dst)
    else:
        shutil.copyfile(src, dst)


def import_socd(root: str | Path, out: str | Path, split: str = "test", viewpoints: Sequence[int] = (1, 2, 3, 4),
                fov_deg: float = 90.0, link: bool = False, overwrite: bool = False,
                estimate_f: bool = True) -> ImportStats:
    """Convert SOCD ``split`` of the given viewpoint sets into our dataset format at ``out``."""
    import cv2

    from .dataset import FORMAT_NAME, FORMAT_VERSION, INDEX_FILE, META_FILE

    root, out = Path(root), Path(out)
    if not (0 < fov_deg < 180):
        raise ValueError(f"--fov must be in (0, 180) degrees, got {fov_deg}")
    if (out / INDEX_FILE).exists() and not overwrite:
        raise FileExistsError(f"{out / INDEX_FILE} exists; choose another --out or pass --overwrite")
    splits = [read_split(root, split, vp) for vp in viewpoints]  # every file checked before writing
    for sub in ("images", "instances", "changes"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    stats = ImportStats()
    with open(out / INDEX_FILE, "w") as index:
        for vp, (path, pairs) in zip(viewpoints, splits):
            kept = 0
            for k, (old, new) in enumerate(pairs):
                stats.pairs_read += 1
                where = f"{path} pair {old.get('pair_id')!r}"
                has = (_has_object(old, where), _has_object(new, where))
                if not ((has[0] and has[1]) if split == "train" else (has[0] or has[1])):
                    stats.pairs_without_objects += 1
                    continue
                rec = _record(root, out, split, vp, kept, old, new, fov_deg, link, stats, where, cv2, estimate_f)
                index.write(json.dumps(rec, separators=(",", ":")) + "\n")
                kept += 1
                stats.pairs_kept += 1
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "categories": list(SOCD_CATEGORIES),
            "view0": "map keyframe (epoch t0)", "view1": "live frame (epoch t1)", "generator": None,
            "import": {"from": "socd", "root": str(root), "split": split, "viewpoints": list(viewpoints),
                       "fov_deg": fov_deg, "carla_tags": {str(k): v for k, v in CARLA_TAGS.items()}}}
    (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return stats


def _record(root: Path, out: Path, split: str, vp: int, idx: int, old: dict, new: dict, fov_deg: float,
            link: bool, stats: ImportStats, where: str, cv2: Any, estimate_f: bool = True) -> dict:
    from ..imageio import read_image

    images, sizes = [], []
    for e in (old, new):
        src = root / e["path"]
        if not src.is_file():
            raise FileNotFoundError(f"{where}: image not found: {src}")
        img = read_image(src, cv2.IMREAD_COLOR)
        images.append(img)
        sizes.append((int(img.shape[1]), int(img.shape[0])))
    objs, matches = convert_pair(old, new, sizes, stats, where)
    views = []
    for v, e in enumerate((old, new)):
        stem = f"{split}{vp}_{idx:06d}_{v}"
        ext = Path(e["path"]).suffix.lower() or ".png"
        rel = f"images/{stem}{ext}"
        _place_image(root / e["path"], out / rel, link)
        w, h = sizes[v]
        view: Dict[str, Any] = {"image": rel, "size": [w, h], "K": _intrinsics(w, h, fov_deg),
                                "epoch": f"t{v}", "objects": objs[v]}
        view.update(_masks(root, out, e, objs[v], (h, w), stem, stats))
        views.append(view)
    F = _estimate_F(images, stats) if estimate_f else None
    if not estimate_f:
        stats.f["not estimated"] += 1
    return {"id": f"socd-{split}{vp}-{idx:06d}", "set": vp, "scene": f"socd-{old.get('pair_id')}",
            "views": views, "matches": matches, "T_0to1": None, "F": F,
            "socd": {"split": split, "viewpoint": vp, "index": idx, "pair_id": old.get("pair_id"),
                     "image_ids": [2 * idx, 2 * idx + 1], "paths": [old["path"], new["path"]],
                     "F_source": "estimated" if F is not None else None}}


class SocdResultsWriter:
    """Predicted changed objects in the COCO results format the authors' evaluator reads
    (``COCO.loadRes``: a list of {image_id, category_id, bbox [x, y, w, h], score}), and the
    COCO ground truth of the changed objects of the same images beside it.

    Image ids: a SOCD import's own (2k old / 2k+1 new, k = the pair's index in the authors'
    loader), else 2p / 2p+1 over the evaluated pairs in order. Category ids: 1-based index
    in the dataset's category list (SOCD: building 1, pole 2, car 3, traffic_sign 4).
    A SOCD import with several viewpoint sets gives one file pair per set (ids repeat across
    sets, as in the authors' per-set annotation files)."""

    def __init__(self, categories: Sequence[str]) -> None:
        self.categories = list(categories)
        self.groups: Dict[Any, Dict[str, list]] = {}
        self.pairs = 0
        self.dropped = Counter()  # predicted class names without a category id

    def add(self, rec: dict, view_sizes: Sequence[Tuple[int, int]], dets: Sequence[Tuple[Any, Sequence[str], Any]],
            gts: Sequence[Tuple[Any, Sequence[str]]]) -> None:
        """One evaluated pair: per view (0 old/keyframe, 1 new/live) the predicted changed objects
        (xyxy boxes, class names, scores) and the changed ground truth (xyxy boxes, class names)."""
        socd = rec.get("socd") if isinstance(rec.get("socd"), dict) else None
        key = socd.get("viewpoint") if socd else None
        g = self.groups.setdefault(key, {"results": [], "images": [], "annotations": []})
        for v in (0, 1):
            img_id = int(socd["image_ids"][v]) if socd else 2 * self.pairs + v
            w, h = view_sizes[v]
            g["images"].append({"id": img_id, "file_name": (socd["paths"][v] if socd else rec["views"][v]["image"]),
                                "width": int(w), "height": int(h)})
            boxes, names, scores = dets[v]
            for b, n, s in zip(np.asarray(boxes, float).reshape(-1, 4), names, np.asarray(scores, float)):
                if n not in self.categories:
                    self.dropped[n] += 1
                    continue
                g["results"].append({"image_id": img_id, "category_id": self.categories.index(n) + 1,
                                     "bbox": _xywh(b), "score": round(float(s), 5)})
            for b, n in zip(np.asarray(gts[v][0], float).reshape(-1, 4), gts[v][1]):
                xywh = _xywh(b)
                g["annotations"].append({"id": len(g["annotations"]) + 1, "image_id": img_id,
                                         "category_id": self.categories.index(n) + 1, "bbox": xywh,
                                         "area": round(xywh[2] * xywh[3], 2), "iscrowd": 0})
        self.pairs += 1

    def write(self, out: str | Path) -> List[Path]:
        """OUT.json (+ OUT.gt.json); with several viewpoint sets OUT.vpN.json (+ .vpN.gt.json) each."""
        out = Path(out)
        if not out.parent.is_dir():
            raise ValueError(f"--export-socd {out}: folder {out.parent} does not exist")
        cats = [{"id": i + 1, "name": c} for i, c in enumerate(self.categories)]
        paths = []
        for key, g in sorted(self.groups.items(), key=lambda kv: (kv[0] is None, kv[0])):
            stem = out.with_suffix("") if len(self.groups) == 1 else out.with_suffix("").with_name(
                f"{out.with_suffix('').name}.vp{key}")
            res, gt = Path(f"{stem}.json"), Path(f"{stem}.gt.json")
            res.write_text(json.dumps(g["results"]) + "\n")
            gt.write_text(json.dumps({"images": g["images"], "annotations": g["annotations"],
                                      "categories": cats}) + "\n")
            paths += [res, gt]
        return paths


def _xywh(b: Sequence[float]) -> List[float]:
    return [round(float(b[0]), 2), round(float(b[1]), 2), round(float(b[2] - b[0]), 2), round(float(b[3] - b[1]), 2)]
