"""Survey encodings kept in the map store: the model runs on the survey keyframes once, at build.

``objcd map build`` encodes every survey keyframe (detections, RoI features, attention, object
graph, pixel patches: the model's ``EncodedView``); ``objcd map update`` and every ``objcd fleet``
worker need exactly these again (EGMNet and the change head compare each live frame with its
nearest keyframe's). The build stores them in the store's ``survey_encodings`` table (schema 2),
one row per keyframe, so later runs read them instead of detecting again:

- ``model_key``: sha256 of the model's weights (every tensor of its state dict), its config, the
  device and the pipeline's ``encoding_settings`` (detection source, class map, score threshold,
  max objects, matching method): another model or other settings find no rows and re-detect,
  saying so in one line;
- ``digest``: the keyframe's ``content_digest`` (image, K, pose, detections, stamp, frame id): a
  keyframe read from another bag than the one encoded is encoded again;
- ``data``: the view's tensors as safetensors bytes in their own dtype (float32 here, lossless:
  the cached path gives the same store as re-detecting, bit for bit), ``meta`` a JSON object
  (image size, external class names).

A store is input like any other: blobs longer than ``MAX_BLOB_BYTES`` are not read, safetensors
never unpickles, and every tensor's dtype and shape is checked against the model before use
(``unpack``); any problem falls back to re-detecting that keyframe, in one log line.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

MAX_BLOB_BYTES = 64 * 2**20  # one keyframe's tensors (the shipped model: ~0.2 MiB at 10 objects)
MAX_META_CHARS = 2**20
MAX_NAME_CHARS = 256
FORMAT = "objcd survey encoding 1"  # part of the key: a new layout never reads an old one


@dataclass
class EncodingRow:
    """One stored keyframe encoding (as read from, or to be written to, the store)."""

    stamp_ns: int
    digest: str
    meta: str
    data: bytes


def model_key(pipe: Any) -> str:
    """What a survey encoding was made with: the model's weights and config, the device, the
    pipeline's ``encoding_settings``."""
    import torch

    model = pipe.model
    h = hashlib.sha256(FORMAT.encode())
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    cfg = dataclasses.asdict(model.cfg) if dataclasses.is_dataclass(model.cfg) else repr(model.cfg)
    dev = next((str(p.device) for p in model.parameters()), "cpu")
    h.update(json.dumps([cfg, dev, pipe.encoding_settings()], sort_keys=True, default=str).encode())
    return h.hexdigest()


def _tensors(view: Any) -> Dict[str, Any]:
    g = view.graph
    out = {"boxes": view.boxes, "labels": view.labels, "scores": view.scores, "O": view.O, "alpha": view.alpha,
           "node_feat": g.node_feat, "edges": g.edges, "edge_feat": g.edge_feat, "appearance": g.appearance,
           "mask": view.mask, "pixels": view.pixels}
    return {k: v.detach().cpu().contiguous() for k, v in out.items() if v is not None}


def pack(view: Any, class_names: Optional[List[str]], stamp_ns: int, digest: str) -> EncodingRow:
    """A keyframe's ``EncodedView`` (and external class names) as a row."""
    from safetensors.torch import save

    if view.graph.boxes is not view.boxes:
        raise ValueError("an EncodedView whose graph boxes are not its boxes cannot be stored")
    meta = {"image_size": [int(v) for v in view.image_size], "class_names": class_names}
    return EncodingRow(int(stamp_ns), digest, json.dumps(meta), save(_tensors(view)))


def _shape_errors(t: Dict[str, Any], model: Any) -> List[str]:
    """What is wrong with the tensors of one stored view for this model (empty: usable)."""
    import torch

    need = {"boxes", "labels", "scores", "O", "alpha", "node_feat", "edges", "edge_feat", "appearance"}
    need |= {"mask"} if model.cfg.segnet else set()
    need |= {"pixels"} if model.cfg.change_pixels else set()
    have = set(t)
    if have != need:
        return [f"tensors {sorted(have ^ need)} missing or unexpected"]
    n, C = int(t["boxes"].shape[0]) if t["boxes"].ndim == 2 else -1, int(model.detector.out_channels)
    e = int(t["edges"].shape[0]) if t["edges"].ndim == 2 else -1
    O = t["O"]
    r = tuple(O.shape[2:]) if O.ndim == 4 else ()
    want = {"boxes": (n, 4), "labels": (n,), "scores": (n,), "O": (n, C) + r, "alpha": (n,) + r,
            "node_feat": (n, C + 2), "edges": (e, 2), "edge_feat": (e, C), "appearance": (n, C)}
    errs = [f"{k} has shape {tuple(t[k].shape)}, not {s}" for k, s in want.items() if tuple(t[k].shape) != s]
    if "mask" in t and (t["mask"].ndim != 3 or t["mask"].shape[0] != n):
        errs.append(f"mask has shape {tuple(t['mask'].shape)}")
    if "pixels" in t and (t["pixels"].ndim != 4 or tuple(t["pixels"].shape[:2]) != (n, 3)):
        errs.append(f"pixels has shape {tuple(t['pixels'].shape)}")
    if n < 0 or len(r) != 2 or errs:
        return errs or ["boxes or O of the wrong rank"]
    for k, v in t.items():
        integer = k in ("labels", "edges")
        if v.dtype != (torch.int64 if integer else torch.float32):
            errs.append(f"{k} is {v.dtype}")
        elif not integer and not bool(torch.isfinite(v).all()):
            errs.append(f"{k} is not finite")
    if not errs and n and (int(t["labels"].min()) < 0 or int(t["labels"].max()) >= len(model.cfg.classes)):
        errs.append("labels outside the model's classes")
    if not errs and e and (int(t["edges"].min()) < 0 or int(t["edges"].max()) >= n):
        errs.append("edges outside the objects")
    return errs


def unpack(row: EncodingRow, model: Any, size: Tuple[int, int]) -> Tuple[Any, Optional[List[str]]]:
    """(EncodedView, class names or None) of a row, checked against the model and the frame size
    ((height, width)); ValueError saying what is wrong."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    from ..model.matching import ObjectGraph
    from ..model.objcdnet import EncodedView

    if len(row.data) > MAX_BLOB_BYTES or len(row.meta) > MAX_META_CHARS:
        raise ValueError(f"stored encoding larger than {MAX_BLOB_BYTES} bytes")
    try:
        t = load(bytes(row.data))
        meta = json.loads(row.meta)
    except (SafetensorError, ValueError, TypeError) as exc:
        raise ValueError(f"unreadable stored encoding ({' '.join(str(exc).split())[:200]})") from None
    errs = _shape_errors(t, model)
    if errs:
        raise ValueError("stored encoding does not fit the model: " + "; ".join(errs[:3]))
    names = meta.get("class_names") if isinstance(meta, dict) else None
    if names is not None and (not isinstance(names, list) or len(names) != len(t["boxes"]) or not all(
            isinstance(x, str) and len(x) <= MAX_NAME_CHARS for x in names)):
        raise ValueError("stored encoding has bad class names")
    if not isinstance(meta, dict) or meta.get("image_size") != [int(size[0]), int(size[1])]:
        raise ValueError(f"stored encoding is for another image size than {size[1]}x{size[0]}")
    boxes = t["boxes"]
    graph = ObjectGraph(boxes, t["node_feat"], t["edges"], t["edge_feat"], appearance=t["appearance"])
    view = EncodedView((int(size[0]), int(size[1])), boxes, t["labels"], t["scores"], t["O"], t["alpha"], graph,
                       t.get("mask"), t.get("pixels"))
    return view, names


@dataclass
class SurveyEncodings:
    """The survey's stored encodings for one model key (``rows`` by stamp), used by ``add_keyframe``
    instead of the model where they fit; with ``collect``, the encodings made meanwhile (``made``:
    what build stores). ``note`` says why the store had none for this key (logged once, at the first
    keyframe that has to be detected)."""

    key: str
    rows: Dict[int, EncodingRow] = field(default_factory=dict)
    collect: bool = False
    note: str = ""
    log: Callable[[str], None] = lambda s: None
    made: List[EncodingRow] = field(default_factory=list)
    hits: int = 0
    misses: int = 0
    said: str = ""  # the one line logged (why keyframes were detected again), "" if none

    def add_keyframe(self, pipe: Any, frame: Any) -> Any:
        """``pipe.add_keyframe(frame)``, from the stored encoding when there is one for this frame."""
        from ..pipeline.keyframes import content_digest

        digest = content_digest(frame)
        row = self.rows.get(int(frame.stamp_ns))
        if row is not None and row.digest == digest:
            try:
                view, names = unpack(row, pipe.model, frame.size)
            except ValueError as exc:
                self._say(f"keyframe {frame.stamp_ns}: {exc}")
            else:
                self.hits += 1
                return pipe.add_encoded_keyframe(frame, view, names, digest=digest)
        elif row is not None:
            self._say(f"keyframe {frame.stamp_ns} is not the one its encoding was made from")
        else:
            self._say(self.note or f"no stored encoding for keyframe {frame.stamp_ns}")
        kf = pipe.add_keyframe(frame)
        if kf.ok:
            self.misses += 1
            if self.collect:
                self.made.append(pack(kf.encoded, kf.class_names, frame.stamp_ns, kf.digest))
        return kf

    def _say(self, why: str) -> None:
        if (self.rows or self.note) and not self.said:
            self.said = f"survey encodings: {why}: detecting the survey keyframes again"
            self.log(self.said)


def from_store(store: Any, pipe: Any, log: Callable[[str], None]) -> SurveyEncodings:
    """The stored encodings of the survey for this pipeline's model and settings."""
    key = model_key(pipe)
    rows, too_big = store.survey_encodings(key, MAX_BLOB_BYTES, MAX_META_CHARS)
    note = ""
    if too_big:
        note = f"{too_big} stored encoding(s) larger than {MAX_BLOB_BYTES} bytes not read"
    elif not rows:
        n = store.survey_encoding_keys()
        note = (f"{store.path} holds them for {n} other model(s) or setting(s), not this one" if n
                else f"{store.path} holds none (built before schema 2)")
    return SurveyEncodings(key, rows, note=note, log=log)


def from_spec(spec: str, pipe: Any, log: Callable[[str], None]) -> SurveyEncodings:
    """``from_store`` on the store at ``spec`` (opened to read them, then closed); a store that cannot
    be read gives none (and the reason, logged at the first keyframe)."""
    from .store import display, open_store

    try:
        store = open_store(spec)
    except (OSError, ValueError) as exc:
        return SurveyEncodings(model_key(pipe), note=f"cannot read {display(spec)} ({exc})", log=log)
    try:
        return from_store(store, pipe, log)
    except (*store.errors, ValueError) as exc:
        return SurveyEncodings(model_key(pipe), note=f"cannot read {display(spec)} ({exc})", log=log)
    finally:
        store.close()


def made_at_build(pipe: Any) -> SurveyEncodings:
    """An empty set that collects every encoding the build makes (to be stored with the survey)."""
    return SurveyEncodings(model_key(pipe), collect=True)


__all__ = ["EncodingRow", "MAX_BLOB_BYTES", "SurveyEncodings", "from_spec", "from_store", "made_at_build", "model_key",
           "pack", "unpack"]
