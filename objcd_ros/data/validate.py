"""``objcd validate``: check a dataset folder and report every problem found.

Each problem names the file (and index line) and the field. Checks: the
metadata and index parse; required fields and types; files exist and are
readable with the declared size; K, T_0to1 and F are well-formed (F agrees with
K and T_0to1 when all are given); boxes lie inside the image; categories are
known; matches are one-to-one and in range (and pair equal instance ids);
instance maps agree with the boxes; change masks cover exactly the changed
objects; (version 2) unmatched reasons are known names on unmatched objects
only, and ignore regions are well-formed boxes of unannotated instances.
Booleans are never accepted where numbers are expected.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import cv2
import numpy as np

from .categories import CATEGORIES
from .dataset import FORMAT_NAME, INDEX_FILE, META_FILE, READ_VERSIONS

REASONS = ("out_of_view", "occluded", "too_small", "removed", "added")


def _num(x: Any) -> bool:
    """A JSON number (bool is an int subclass in Python, but not a number here)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _box(b: Any) -> bool:
    return isinstance(b, list) and len(b) == 4 and all(_num(x) for x in b) and bool(np.all(np.isfinite(b)))


@dataclass(frozen=True)
class Problem:
    file: str
    line: Optional[int]
    field: str
    message: str

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line is not None else self.file
        return f"{where}: {self.field}: {self.message}" if self.field else f"{where}: {self.message}"


def _is_matrix(x: Any, shape: tuple[int, int]) -> bool:
    if not isinstance(x, list) or any(not isinstance(r, list) or not all(_num(v) for v in r) for r in x):
        return False
    try:
        a = np.array(x, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return a.shape == shape and bool(np.all(np.isfinite(a)))


class _Checker:
    def __init__(self, root: Path, check_pixels: bool, box_tol: float, check_files: bool = True) -> None:
        self.root = root
        self.check_files = check_files
        self.problems: list[Problem] = []
        self.check_pixels = check_pixels
        self.box_tol = box_tol
        self.line: Optional[int] = None

    def add(self, field: str, msg: str, file: str = INDEX_FILE) -> None:
        self.problems.append(Problem(file, self.line if file == INDEX_FILE else None, field, msg))

    def image(self, rel: Any, field: str, flags: int) -> Optional[np.ndarray]:
        if not isinstance(rel, str) or not rel:
            self.add(field, f"must be a relative file path, got {rel!r}")
            return None
        p = self.root / rel
        if not p.is_file():
            self.add(field, f"file {rel} does not exist")
            return None
        if not self.check_files:
            return None
        img = cv2.imread(str(p), flags)
        if img is None:
            self.add(field, f"file {rel} is not a readable image")
        return img

    def record(self, rec: Any, categories: set[str], seen: set[str]) -> None:
        if not isinstance(rec, dict):
            self.add("", "record is not a JSON object")
            return
        pid = rec.get("id")
        if not isinstance(pid, (str, int)) or pid == "":
            self.add("id", "missing or not a string")
        elif str(pid) in seen:
            self.add("id", f"duplicate pair id {pid!r}")
        else:
            seen.add(str(pid))
        if "set" in rec and rec["set"] is not None and not _int(rec["set"]):
            self.add("set", f"must be an integer or null, got {rec['set']!r}")
        views = rec.get("views")
        if not isinstance(views, list) or len(views) != 2:
            self.add("views", "must be a list of exactly 2 views (map keyframe, live)")
            return
        counts, ids, insts, changed = [], [], [], []
        for v, view in enumerate(views):
            n, vid, inst, ch = self.view(view, f"views[{v}]", categories)
            counts.append(n)
            ids.append(vid)
            insts.append(inst)
            changed.append(ch)
        matched = self.matches(rec.get("matches"), counts, ids)
        if matched is not None:
            self.reasons(views, matched, insts, ids)
        self.geometry(rec, views)

    def reasons(self, views: list, matched: tuple[set, set], insts: list, ids: list) -> None:
        """Unmatched reasons: known names, on unmatched objects only, removed/added in the right view,
        never on an instance the other view annotates too."""
        for v, view in enumerate(views):
            if not isinstance(view, dict) or not isinstance(view.get("objects"), list):
                continue
            for i, o in enumerate(view["objects"]):
                if not isinstance(o, dict) or "reason" not in o:
                    continue
                r, f = o["reason"], f"views[{v}].objects[{i}].reason"
                if not isinstance(r, str) or r not in REASONS:
                    self.add(f, f"must be one of {', '.join(REASONS)}, got {r!r}")
                elif i in matched[v]:
                    self.add(f, f"{r!r} on a matched object")
                elif _int(o.get("id")) and o["id"] in [x for x in ids[1 - v] if x is not None]:
                    self.add(f, f"{r!r} but instance {o['id']} is annotated in view {1 - v} (it should be matched)")
                elif (r == "removed" and v == 1) or (r == "added" and v == 0):
                    self.add(f, f"{r!r} is impossible in view {v}")
                elif r in ("removed", "added") and o.get("changed") is False:
                    self.add(f, f"{r!r} object must have changed: true")
                elif (r in ("removed", "added") and self.check_pixels and _int(o.get("id"))
                      and insts[1 - v] is not None and bool(np.any(insts[1 - v] == o["id"]))):
                    self.add(f, f"{r!r} but instance {o['id']} has pixels in view {1 - v}'s instance map")

    def view(self, view: Any, f: str, categories: set[str]):
        """Check one view; returns (number of objects, their ids, the instance map, changed flags)."""
        if not isinstance(view, dict):
            self.add(f, "must be an object")
            return 0, [], None, []
        W, H = self._view_frame(view, f)
        objs = view.get("objects")
        if not isinstance(objs, list):
            self.add(f"{f}.objects", "must be a list")
            objs = []
        boxes, vids, ch = [], [], []
        for i, o in enumerate(objs):
            b, vid, c = self._object(o, f"{f}.objects[{i}]", categories, W, H)
            boxes.append(b), vids.append(vid), ch.append(c)
        inst = self._instances(view, f, W, H)
        if inst is not None and self.check_pixels:
            self._boxes_match_masks(inst, {i: (b, vid) for i, (b, vid) in enumerate(zip(boxes, vids))},
                                    f"{f}.objects", view["instances"])
        ign_ids = self.ignore(view.get("ignore"), f, W, H, set(x for x in vids if x is not None))
        if inst is not None and self.check_pixels and ign_ids:
            self._boxes_match_masks(inst, ign_ids, f"{f}.ignore", view["instances"])
        if view.get("change_mask") is not None:
            self._change_mask(view["change_mask"], f"{f}.change_mask", W, H, inst, vids, ch)
        if view.get("depth") is not None:
            d = self.image(view["depth"], f"{f}.depth", cv2.IMREAD_UNCHANGED)
            if d is not None and (d.dtype != np.uint16 or d.ndim != 2):
                self.add(f"{f}.depth", "must be a single-channel 16-bit PNG (millimetres)")
        return len(objs), vids, inst, ch

    def _view_frame(self, view: dict, f: str) -> tuple[Optional[int], Optional[int]]:
        """Size, image and K of a view; returns (W, H), None each when the size is bad."""
        size = view.get("size")
        W = H = None
        if not (isinstance(size, list) and len(size) == 2 and all(_int(s) and s > 0 for s in size)):
            self.add(f"{f}.size", f"must be [width, height] positive integers, got {size!r}")
        else:
            W, H = size
        img = self.image(view.get("image"), f"{f}.image", cv2.IMREAD_COLOR)
        if img is not None and W is not None and (img.shape[1], img.shape[0]) != (W, H):
            self.add(f"{f}.image", f"image is {img.shape[1]}x{img.shape[0]}, size says {W}x{H}")
        if not _is_matrix(view.get("K"), (3, 3)):
            self.add(f"{f}.K", "must be a finite 3x3 matrix")
        elif abs(np.linalg.det(np.array(view["K"], dtype=float))) < 1e-9:
            self.add(f"{f}.K", "is singular")
        return W, H

    def _object(self, o: Any, of: str, categories: set[str], W: Optional[int], H: Optional[int]):
        """One object of a view; returns (box or None, id or None, changed)."""
        if not isinstance(o, dict):
            self.add(of, "must be an object")
            return None, None, False
        cat = o.get("category")
        if not isinstance(cat, str):
            self.add(f"{of}.category", f"must be a category name (string), got {cat!r}")
        elif cat not in categories:
            self.add(f"{of}.category", f"unknown category {cat!r}")
        b = o.get("box")
        if not _box(b):
            self.add(f"{of}.box", f"must be [x1, y1, x2, y2] numbers, got {b!r}")
            b = None
        else:
            if b[2] <= b[0] or b[3] <= b[1]:
                self.add(f"{of}.box", f"empty box {b} (needs x2 > x1 and y2 > y1)")
            if W is not None and (b[0] < -self.box_tol or b[1] < -self.box_tol or
                                  b[2] > W + self.box_tol or b[3] > H + self.box_tol):
                self.add(f"{of}.box", f"box {b} outside the {W}x{H} image")
        if "changed" in o and not isinstance(o["changed"], bool):
            self.add(f"{of}.changed", f"must be true or false, got {o['changed']!r}")
        for key in ("id", "area"):
            if key in o and not _int(o[key]):
                self.add(f"{of}.{key}", f"must be an integer, got {o[key]!r}")
        return b, (o.get("id") if _int(o.get("id")) else None), o.get("changed") is True

    def _instances(self, view: dict, f: str, W: Optional[int], H: Optional[int]) -> Optional[np.ndarray]:
        """The view's instance map when it is a readable 8/16-bit map of the view's size."""
        if view.get("instances") is None:
            return None
        inst = self.image(view["instances"], f"{f}.instances", cv2.IMREAD_UNCHANGED)
        if inst is None:
            return None
        if inst.ndim != 2 or inst.dtype not in (np.uint8, np.uint16):
            self.add(f"{f}.instances", "must be a single-channel 8- or 16-bit PNG")
            return None
        if W is not None and inst.shape != (H, W):
            self.add(f"{f}.instances", f"is {inst.shape[1]}x{inst.shape[0]}, size says {W}x{H}")
            return None
        return inst

    def _boxes_match_masks(self, inst: np.ndarray, items: dict, prefix: str, name: str) -> None:
        """Each {index: (box, id)} with an id: the instance has pixels and its mask's box is the box."""
        from scipy import ndimage

        slices = ndimage.find_objects(inst.astype(np.int32))  # bounding slices of ids 1..max
        for i, (b, vid) in items.items():
            if b is None or not isinstance(vid, int):
                continue
            sl = slices[vid - 1] if 0 < vid <= len(slices) else None
            if sl is None:
                self.add(f"{prefix}[{i}].id", f"instance {vid} has no pixels in {name}")
                continue
            mb = [sl[1].start, sl[0].start, sl[1].stop, sl[0].stop]
            if max(abs(a - c) for a, c in zip(mb, b)) > self.box_tol:
                self.add(f"{prefix}[{i}].box", f"box {b} differs from its instance mask's box {mb}")

    def _change_mask(self, path: Any, f: str, W: Optional[int], H: Optional[int], inst: Optional[np.ndarray],
                     vids: list, ch: list) -> None:
        """The change mask: single channel, the view's size, the union of the changed objects' masks."""
        cm = self.image(path, f, cv2.IMREAD_UNCHANGED)
        if cm is None:
            return
        if cm.ndim != 2:
            self.add(f, "must be a single-channel PNG")
        elif W is not None and cm.shape != (H, W):
            self.add(f, f"is {cm.shape[1]}x{cm.shape[0]}, size says {W}x{H}")
        elif inst is not None and self.check_pixels and all(isinstance(x, int) for x in vids):
            want = np.isin(inst, [x for x, c in zip(vids, ch) if c])
            bad = int(np.count_nonzero(want != (cm > 0)))
            if bad:
                self.add(f, f"{bad} pixels disagree with the changed objects' instance masks")

    def ignore(self, ign: Any, f: str, W: Optional[int], H: Optional[int], annotated: set) -> dict:
        """Check a view's ignore regions; returns {index: (box, id)} of those with an id."""
        out: dict = {}
        if ign is None:
            return out
        if not isinstance(ign, list):
            self.add(f"{f}.ignore", "must be a list of {box, id?, area?} objects")
            return out
        for k, g in enumerate(ign):
            gf = f"{f}.ignore[{k}]"
            if not isinstance(g, dict):
                self.add(gf, "must be an object with a box")
                continue
            b = g.get("box")
            if not _box(b):
                self.add(f"{gf}.box", f"must be [x1, y1, x2, y2] numbers, got {b!r}")
                continue
            if b[2] <= b[0] or b[3] <= b[1]:
                self.add(f"{gf}.box", f"empty box {b} (needs x2 > x1 and y2 > y1)")
            elif W is not None and (b[0] < -self.box_tol or b[1] < -self.box_tol or
                                    b[2] > W + self.box_tol or b[3] > H + self.box_tol):
                self.add(f"{gf}.box", f"box {b} outside the {W}x{H} image")
            for key in ("id", "area"):
                if key in g and not _int(g[key]):
                    self.add(f"{gf}.{key}", f"must be an integer, got {g[key]!r}")
            if _int(g.get("id")):
                if g["id"] in annotated:
                    self.add(f"{gf}.id", f"instance {g['id']} is also an annotated object")
                else:
                    out[k] = (b, g["id"])
        return out

    def matches(self, m: Any, counts: list[int], ids: list[list]) -> Optional[tuple[set, set]]:
        if m is None:
            self.add("matches", "missing (use [] when no object is matched)")
            return None
        if not isinstance(m, list):
            self.add("matches", "must be a list of [i, j] pairs")
            return None
        used: tuple[set, set] = (set(), set())
        for k, p in enumerate(m):
            if not (isinstance(p, list) and len(p) == 2 and all(_int(x) for x in p)):
                self.add(f"matches[{k}]", f"must be [i, j] integers, got {p!r}")
                continue
            for v in (0, 1):
                if not 0 <= p[v] < counts[v]:
                    self.add(f"matches[{k}]", f"index {p[v]} out of range for view {v} ({counts[v]} objects)")
                elif p[v] in used[v]:
                    self.add(f"matches[{k}]", f"object {p[v]} of view {v} matched twice")
                used[v].add(p[v])
            if all(0 <= p[v] < counts[v] for v in (0, 1)):
                a, b = ids[0][p[0]], ids[1][p[1]]
                if isinstance(a, int) and isinstance(b, int) and a != b:
                    self.add(f"matches[{k}]", f"pairs instance {a} with instance {b}")
        return used

    def geometry(self, rec: dict, views: list) -> None:
        T, F = rec.get("T_0to1"), rec.get("F")
        if T is not None:
            if not _is_matrix(T, (4, 4)):
                self.add("T_0to1", "must be a finite 4x4 matrix or null")
                T = None
            else:
                Ta = np.array(T, dtype=float)
                R = Ta[:3, :3]
                if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
                    self.add("T_0to1", "rotation block is not a rotation matrix")
                    T = None
                elif not np.allclose(Ta[3], [0, 0, 0, 1]):
                    self.add("T_0to1", "last row must be [0, 0, 0, 1]")
        if F is not None:
            if not _is_matrix(F, (3, 3)):
                self.add("F", "must be a finite 3x3 matrix or null")
                return
            Ks = [v.get("K") for v in views if isinstance(v, dict)]
            if T is not None and len(Ks) == 2 and all(_is_matrix(k, (3, 3)) for k in Ks):
                from ..geometry import fundamental_from_poses

                try:
                    Fp = fundamental_from_poses(np.array(Ks[0], float), np.array(Ks[1], float), np.array(T, float))
                except ValueError as exc:
                    self.add("F", f"cannot recompute from K and T_0to1: {exc}")
                    return
                Fa = np.array(F, dtype=float)
                n = np.linalg.norm(Fa)
                if np.linalg.norm(Fp) == 0:
                    if n > 1e-9:
                        self.add("F", "must be all zero for a pure rotation / zero baseline T_0to1")
                elif n == 0 or min(np.linalg.norm(Fa / n - Fp), np.linalg.norm(Fa / n + Fp)) > 1e-3:
                    self.add("F", "disagrees with the F computed from K0, K1 and T_0to1")


def validate_dataset(root: str | Path, check_pixels: bool = True, box_tol: float = 1.0,
                     max_records: Optional[int] = None, check_files: bool = True) -> list[Problem]:
    """All problems of the dataset at ``root`` (an empty list means valid).

    ``check_files=False`` only checks that the named files exist (no decoding,
    so no pixel checks either): the quick structural check ``synth-report`` runs.
    """
    root = Path(root)
    if not root.is_dir():
        return [Problem(str(root), None, "", "is not a directory")]
    c = _Checker(root, check_pixels and check_files, box_tol, check_files)
    categories = set(CATEGORIES)
    meta_path = root / META_FILE
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
            if not isinstance(meta, dict):
                raise ValueError("not a JSON object")
            if meta.get("format") not in (None, FORMAT_NAME):
                c.add("format", f"expected {FORMAT_NAME!r}, got {meta.get('format')!r}", META_FILE)
            ver = meta.get("version", 1)
            if not _int(ver) or ver not in READ_VERSIONS:
                c.add("version", f"must be one of {', '.join(map(str, READ_VERSIONS))}, got {ver!r}", META_FILE)
            cats = meta.get("categories", list(CATEGORIES))
            if not (isinstance(cats, list) and cats and all(isinstance(x, str) for x in cats)):
                c.add("categories", "must be a non-empty list of names", META_FILE)
            elif len(set(cats)) != len(cats):
                c.add("categories", "contains duplicates", META_FILE)
            else:
                categories = set(cats)
        except ValueError as exc:
            c.add("", f"invalid JSON: {exc}", META_FILE)
    index = root / INDEX_FILE
    if not index.is_file():
        c.add("", "missing: the dataset index (one JSON object per line)", INDEX_FILE)
        return c.problems
    seen: set[str] = set()
    n = 0
    with open(index) as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            c.line = lineno
            try:
                rec = json.loads(line)
            except ValueError as exc:
                c.add("", f"invalid JSON: {exc}")
                continue
            c.record(rec, categories, seen)
            n += 1
            if max_records is not None and n >= max_records:
                break
    if n == 0:
        c.line = None
        c.add("", "contains no pairs")
    return c.problems
