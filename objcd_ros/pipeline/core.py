"""``ChangePipeline``: a live Frame in, a ``PipelineResult`` or a ``Skip`` out.

Steps of ``process(frame)`` (timed, milliseconds, in ``timings_ms``):
``associate`` (keyframe store), ``fundamental`` (poses + K, else estimated from
the images with the keyframe's cached features, running concurrently with the
live ``encode``), ``encode`` (the live detector, or the external boxes),
``match`` (EGMNet + change net against the keyframe's cached encoding),
``visibility`` (DISAPPEARED -> OUT_OF_VIEW with poses), ``total``.
Thread-safe: one ``process`` / ``add_keyframe`` / ``set_thresholds`` at a time. The model is
only read: thresholds and method travel with each call (``settings``), so pipelines may share one.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from .class_map import ClassMap
from .fundamental import (EstimationSettings, FSource, FundamentalChoice, estimated, from_poses, keyframe_features,
                          rotation_homography_from_poses)
from .frame import ExternalDetections, Frame
from .keyframes import Keyframe, KeyframeStore, content_digest, keyframe_id_for
from .skip import Skip, SkipReason
from .visibility import rays_visible

DETECTION_SOURCES = ("model", "external")
#: the settings a keyframe's encoding depends on (besides the model and the frame): changing one
#: re-encodes the keyframes; ``ChangePipeline.encoding_settings`` gives them with the detection source
ENCODING_SETTINGS = ("score_threshold", "max_objects", "method")


@dataclass
class PipelineConfig:
    """Settings of the pipeline that are not model settings (see ``ChangePipeline.set_thresholds``)."""

    detection_source: str = "model"  # model | external (boxes from Frame.detections)
    keyframe_capacity: int = 50
    keyframe_max_bytes: int = 0  # memory bound of the keyframe store (0 = none)
    assoc_max_distance_m: float = 10.0
    assoc_max_angle_deg: float = 45.0
    visibility: bool = True
    near_m: float = 1.0
    far_m: float = 80.0
    estimation: EstimationSettings = field(default_factory=EstimationSettings)
    concurrent_estimation: bool = True
    class_map: Optional[ClassMap] = None  # external detectors: their class ids -> our category names
    max_image_pixels: int = 3840 * 2160  # frames above are refused (IMAGE_TOO_LARGE); the node's parameter

    def __post_init__(self) -> None:
        if self.detection_source not in DETECTION_SOURCES:
            raise ValueError(f"detection_source must be one of {DETECTION_SOURCES}, got {self.detection_source!r}")
        if not 0 < self.near_m < self.far_m:
            raise ValueError(f"visibility limits need 0 < near < far, got {self.near_m}, {self.far_m}")


@dataclass
class KeyframeInfo:
    keyframe_id: str
    stamp_ns: int
    frame_id: str
    image_size: Tuple[int, int]  # (height, width)


@dataclass
class PipelineResult:
    """One compared pair. ``change`` is the model's ``ChangeResult`` with statuses
    final (OUT_OF_VIEW applied) and class names of the external detector when
    used; ``map_object_ids[i]`` is the id of keyframe detection i. F is None for NONE.
    ``live_view`` is the live frame's ``EncodedView`` (detections, RoI features, object graph):
    what the object map compares beyond the change result."""

    stamp_ns: int
    frame_id: str
    image_size: Tuple[int, int]
    keyframe: KeyframeInfo
    change: Any
    map_object_ids: List[str]
    F: Optional[np.ndarray]
    f_source: FSource
    inliers: int
    f_reason: str
    association: str
    timings_ms: Dict[str, float]
    ok: bool = True
    live_view: Any = field(default=None, repr=False, compare=False)


PipelineOutput = Union[PipelineResult, Skip]


@dataclass
class _Tally:
    """What encoding a live frame counts (clipped boxes, classes the model or the class map lacks), kept
    apart so an encoding made ahead counts only when ``process`` uses it."""

    clipped: int = 0
    unknown: int = 0
    unmapped: List[str] = field(default_factory=list)


@dataclass
class LiveEncoding:
    """A live frame's encoding made ahead of its ``process`` call (``ChangePipeline.encode_ahead``, e.g. on
    another thread): the view and class names, or the error the encoder raised; the settings version it
    was made with (``process`` encodes again when they changed); ``ms`` its time."""

    frame: Frame
    version: int
    settings: Any
    view: Any = None
    names: Optional[List[str]] = None
    error: Optional[BaseException] = None
    tally: _Tally = field(default_factory=_Tally)
    ms: float = 0.0


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


class ChangePipeline:
    """The rclpy-free core shared by the node and offline replay.

    ``model`` is an ``OBJCDNet`` (inference only). ``add_keyframe(frame)`` encodes
    and stores a map keyframe; ``process(frame)`` compares a live frame with its
    associated keyframe.
    """

    def __init__(self, model: Any, config: Optional[PipelineConfig] = None) -> None:
        self.model = model
        self.config = config or PipelineConfig()
        c = self.config
        self.store = KeyframeStore(c.keyframe_capacity, c.assoc_max_distance_m, c.assoc_max_angle_deg,
                                   c.keyframe_max_bytes)
        self._lock = threading.RLock()
        self._version = 0
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="objcd-fest")
        self.keyframes_encoded = 0  # keyframe encodings made (a re-sent identical keyframe makes none)
        self.unknown_class_detections = 0  # external detections (live + new keyframes) of a class the model lacks
        self.clipped_detections = 0  # external boxes cut to the image (or dropped: nothing left inside it)
        self.settings = model.settings()  # effective inference settings; the model's own until set_thresholds
        self._evict_warned = False

    def eviction_warning(self) -> Optional[str]:
        """Once per pipeline, after its first eviction: the warning that keyframe_capacity is
        reached (None before that and after it was given)."""
        with self._lock:
            if not self.store.evicted or self._evict_warned:
                return None
            self._evict_warned = True
            return (f"keyframe_capacity {self.store.capacity} reached: the oldest keyframes are evicted and "
                    f"live frames cannot use them (counted in keyframes_evicted; raise keyframe_capacity to "
                    f"keep them all)")

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        self.store.clear()

    # ------------------------------------------------------------------ settings
    def set_thresholds(self, *, gamma: Optional[float] = None, change_threshold: Optional[float] = None,
                       mu: Optional[Union[float, str]] = None, score_threshold: Optional[float] = None,
                       max_objects: Optional[int] = None, method: Optional[str] = None,
                       assoc_max_distance_m: Optional[float] = None, assoc_max_angle_deg: Optional[float] = None,
                       near_m: Optional[float] = None, far_m: Optional[float] = None) -> None:
        """Run-time changes (None: unchanged). A negative gamma, change_threshold or
        score_threshold, or an empty method, means the model file's own value: resolved here,
        once; ``settings`` holds the effective values. The model itself is never changed.
        Detection settings (score threshold, max objects, method) make the keyframes be
        re-encoded on their next use."""
        own = self.model.settings()
        new = {"gamma": gamma, "change_threshold": change_threshold, "score_threshold": score_threshold}
        new = {k: (getattr(own, k) if float(v) < 0 else float(v)) for k, v in new.items() if v is not None}
        if method is not None:
            new["method"] = method or own.method
        if mu is not None:
            new["mu"] = mu
        if max_objects is not None:
            new["max_objects"] = int(max_objects)
        near = self.config.near_m if near_m is None else float(near_m)
        far = self.config.far_m if far_m is None else float(far_m)
        if not 0 < near < far:
            raise ValueError(f"visibility limits need 0 < near < far, got {near}, {far}")
        with self._lock:
            settings = dataclasses.replace(self.settings, **new)  # validated
            if any(getattr(settings, k) != getattr(self.settings, k) for k in ENCODING_SETTINGS):
                self._version += 1
            self.settings = settings
            if assoc_max_distance_m is not None:
                self.config.assoc_max_distance_m = self.store.max_distance_m = float(assoc_max_distance_m)
            if assoc_max_angle_deg is not None:
                self.config.assoc_max_angle_deg = self.store.max_angle_deg = float(assoc_max_angle_deg)
            self.config.near_m, self.config.far_m = near, far

    # ------------------------------------------------------------------ encoding
    def _encode(self, frame: Frame, count_unknown: bool = True) -> Tuple[Any, Optional[List[str]]]:
        """EncodedView of a frame and, with external detections, their class names.

        A detection of a class the model does not know is encoded with label 0
        (``classes[0]``: that class's mask channel); the result keeps the detector's
        own class name. Such detections are counted in ``unknown_class_detections``."""
        tally = _Tally()
        try:
            return self._encode_with(frame, self.settings, tally)
        finally:
            if count_unknown:
                self._count(tally)

    def _encode_with(self, frame: Frame, settings: Any, tally: _Tally) -> Tuple[Any, Optional[List[str]]]:
        """``_encode`` with given settings; its counts go to ``tally`` (before the model runs)."""
        if self.config.detection_source == "external":
            dets = frame.detections
            if dets is None:
                raise LookupError("detection source is 'external' but the frame has no detections")
            if self.config.class_map is not None:
                tally.unmapped = self.config.class_map.unmapped_ids(dets)
                dets = self.config.class_map.apply(dets, count=False)
            dets, tally.clipped = clip_to_image(dets, frame.size)
            dets = dets.top(settings.max_objects)
            classes = self.model.cfg.classes
            labels = np.array([classes.index(n) if n in classes else 0 for n in dets.class_names], np.int64)
            tally.unknown = sum(1 for n in dets.class_names if n not in classes)
            return (self.model.encode(frame.image, dets.boxes, labels, dets.scores, settings=settings),
                    list(dets.class_names))
        return self.model.encode(frame.image, settings=settings), None

    def _count(self, tally: _Tally) -> None:
        if self.config.class_map is not None:
            self.config.class_map.count_unmapped(tally.unmapped)
        self.clipped_detections += tally.clipped
        self.unknown_class_detections += tally.unknown

    def encode_ahead(self, frame: Frame) -> Optional[LiveEncoding]:
        """The live encoding ``process(frame)`` would make, made now (thread-safe beside ``process``: the
        pipeline's lock is not taken; the detector has its own); None when ``process`` would not reach the
        encoder (the frame too large, no keyframe near it, external detections missing). Counted only
        when ``process(frame, ahead=...)`` uses it, so the pipeline's counters and results are those of
        ``process(frame)``."""
        settings, version = self.settings, self._version
        if self._too_large(frame) is not None or (
                self.config.detection_source == "external" and frame.detections is None):
            return None
        if self.store.associate(frame)[0] is None:
            return None
        enc = LiveEncoding(frame, version, settings)
        t0 = time.perf_counter()
        try:
            enc.view, enc.names = self._encode_with(frame, settings, enc.tally)
        except Exception as exc:  # raised by process, where the serial encode would have raised it
            enc.error = exc
        enc.ms = _ms(t0)
        return enc

    def _live_encoding(self, frame: Frame, ahead: Optional[LiveEncoding]) -> Tuple[Any, Optional[List[str]]]:
        """The live frame's encoding: ``ahead``'s when it was made for this frame with the current settings,
        else made now."""
        if ahead is None or ahead.frame is not frame or ahead.version != self._version or \
                ahead.settings != self.settings:
            return self._encode(frame)
        self._count(ahead.tally)
        if ahead.error is not None:
            raise ahead.error
        return ahead.view, ahead.names

    def _too_large(self, frame: Frame) -> Optional[Skip]:
        h, w = frame.size
        cap = self.config.max_image_pixels
        if h * w <= cap:
            return None
        return Skip(frame.stamp_ns, frame.frame_id, SkipReason.IMAGE_TOO_LARGE,
                    f"{w}x{h} pixels is more than max_image_pixels {cap}")

    def add_keyframe(self, frame: Frame, keyframe_id: Optional[str] = None) -> Union[Keyframe, Skip]:
        """Encode and store a map keyframe (replacing one with the same id). A keyframe
        already stored with the same id and content (``content_digest``, e.g. a latched
        keyframe received again after re-activation) is returned as it is, ``reused``."""
        with self._lock:
            big = self._too_large(frame)
            if big is not None:
                return big
            kid = keyframe_id or keyframe_id_for(frame)
            digest = content_digest(frame)
            old = self.store.get(kid)
            if old is not None and old.digest == digest:  # (re-encoded on its next use if settings changed)
                old.reused = True
                return old
            kf = Keyframe(kid, frame, digest=digest)
            skip = self._ensure_encoded(kf)
            if skip is not None:
                return skip
            self.store.add(kf)
            return kf

    def encoding_settings(self) -> Dict[str, Any]:
        """What a keyframe's encoding depends on besides the model and the frame: the detection source,
        the class map of external detections and the detection settings (``ENCODING_SETTINGS``)."""
        cm = self.config.class_map
        with self._lock:
            own = {k: getattr(self.settings, k) for k in ENCODING_SETTINGS}
        return {"detection_source": self.config.detection_source, **own,
                "class_map": None if cm is None else [sorted(cm.mapping.items()), cm.unmapped]}

    def add_encoded_keyframe(self, frame: Frame, encoded: Any, class_names: Optional[List[str]] = None,
                             keyframe_id: Optional[str] = None, digest: Optional[str] = None
                             ) -> Union[Keyframe, Skip]:
        """Store a map keyframe with an encoding made earlier by this model with the same
        ``encoding_settings`` (the caller's guarantee: e.g. read back from a map store) instead of
        running the model; as ``add_keyframe`` otherwise (a later change of the detection settings
        re-encodes it)."""
        with self._lock:
            big = self._too_large(frame)
            if big is not None:
                return big
            kf = Keyframe(keyframe_id or keyframe_id_for(frame), frame, digest=digest or content_digest(frame))
            kf.encoded, kf.class_names, kf.encoded_version = encoded, class_names, self._version
            kf.object_ids = [f"{kf.keyframe_id}/{i}" for i in range(int(encoded.boxes.shape[0]))]
            self.store.add(kf)
            return kf

    def _ensure_encoded(self, kf: Keyframe) -> Optional[Skip]:
        if kf.encoded is not None and kf.encoded_version == self._version:
            return None
        try:
            kf.encoded, kf.class_names = self._encode(kf.frame, count_unknown=kf.encoded is None)
        except LookupError as exc:
            return Skip(kf.frame.stamp_ns, kf.frame.frame_id, SkipReason.MISSING_DETECTIONS, str(exc))
        except (ValueError, RuntimeError) as exc:
            return Skip(kf.frame.stamp_ns, kf.frame.frame_id, SkipReason.MODEL_ERROR, str(exc))
        kf.encoded_version = self._version
        self.keyframes_encoded += 1
        kf.object_ids = [f"{kf.keyframe_id}/{i}" for i in range(int(kf.encoded.boxes.shape[0]))]
        return None

    def _estimate(self, kf: Keyframe, frame: Frame) -> FundamentalChoice:
        s = self.config.estimation
        if not s.enabled:
            return estimated(kf.frame.image, None, frame.image, s)
        key = (s.feature, s.max_features, s.scale)
        if kf.features is None or kf.features_key != key:
            kf.features = keyframe_features(kf.frame.image, s)
            kf.features_key = key
            self.store.recount(kf)
        return estimated(kf.frame.image, kf.features, frame.image, s)

    # ------------------------------------------------------------------ processing
    def process(self, frame: Frame, ahead: Optional[LiveEncoding] = None) -> PipelineOutput:
        """Compare one live frame with its keyframe; a ``Skip`` says why not. ``ahead``: the frame's
        ``encode_ahead`` (the same result; ``timings_ms["encode"]`` is then its time, not part of
        ``total``)."""
        with self._lock:
            big = self._too_large(frame)
            return big if big is not None else self._process(frame, ahead)

    def _process(self, frame: Frame, ahead: Optional[LiveEncoding] = None) -> PipelineOutput:
        t_all = time.perf_counter()
        timings: Dict[str, float] = {}
        t0 = time.perf_counter()
        kf, how = self.store.associate(frame)
        timings["associate"] = _ms(t0)
        if kf is None:
            reason = SkipReason.NO_KEYFRAME if len(self.store) == 0 else SkipReason.NO_KEYFRAME_NEAR
            return Skip(frame.stamp_ns, frame.frame_id, reason, how)
        if self.config.detection_source == "external" and frame.detections is None:
            return Skip(frame.stamp_ns, frame.frame_id, SkipReason.MISSING_DETECTIONS,
                        "detection source is 'external' but the frame has no detections")
        skip = self._ensure_encoded(kf)
        if skip is not None:
            return Skip(frame.stamp_ns, frame.frame_id, skip.reason, f"keyframe {kf.keyframe_id}: {skip.detail}")
        # F: poses first; estimation runs beside the live encoder
        t0 = time.perf_counter()
        fchoice = from_poses(kf.frame, frame)
        future = None
        if fchoice is None:
            if self.config.concurrent_estimation:
                future = self._pool.submit(self._estimate, kf, frame)
            else:
                fchoice = self._estimate(kf, frame)
        timings["fundamental"] = _ms(t0)
        t0 = time.perf_counter()
        try:
            live_view, live_names = self._live_encoding(frame, ahead)
        except (LookupError, ValueError, RuntimeError) as exc:
            if future is not None:
                future.result()  # never leave the estimation running past this call
            reason = SkipReason.MISSING_DETECTIONS if isinstance(exc, LookupError) else SkipReason.MODEL_ERROR
            return Skip(frame.stamp_ns, frame.frame_id, reason, str(exc))
        timings["encode"] = ahead.ms if ahead is not None and ahead.view is live_view else _ms(t0)
        if future is not None:
            t1 = time.perf_counter()
            fchoice = future.result()
            timings["fundamental_wait"] = _ms(t1)
        assert fchoice is not None
        t0 = time.perf_counter()
        try:
            H = None  # the model's position prior (beyond the paper), for small baselines with known poses
            if getattr(self.model.cfg, "position_prior", "none") == "homography":
                H = rotation_homography_from_poses(kf.frame, frame, self.model.cfg.homography_max_baseline)
            result = self.model.infer(live_view, kf.encoded, fchoice.F, H, settings=self.settings)
        except (ValueError, RuntimeError) as exc:
            return Skip(frame.stamp_ns, frame.frame_id, SkipReason.MODEL_ERROR, str(exc))
        timings["match"] = _ms(t0)
        if live_names is not None or kf.class_names is not None:
            _rename(result, live_names, kf.class_names)
        t0 = time.perf_counter()
        self._apply_visibility(result, kf, frame)
        timings["visibility"] = _ms(t0)
        timings["total"] = _ms(t_all)
        kfr = kf.frame
        return PipelineResult(
            stamp_ns=frame.stamp_ns, frame_id=frame.frame_id, image_size=frame.size,
            keyframe=KeyframeInfo(kf.keyframe_id, kfr.stamp_ns, kfr.frame_id, kfr.size), change=result,
            map_object_ids=list(kf.object_ids), F=fchoice.F, f_source=fchoice.source, inliers=fchoice.inliers,
            f_reason=fchoice.reason, association=how, timings_ms=timings, live_view=live_view)

    def _apply_visibility(self, result: Any, kf: Keyframe, frame: Frame) -> None:
        """DISAPPEARED keyframe objects the live camera could not see become OUT_OF_VIEW
        (and leave the keyframe change mask)."""
        from ..model.status import ChangeStatus

        c = self.config
        kfr = kf.frame
        if not c.visibility or kfr.pose is None or frame.pose is None or kfr.K is None or frame.K is None:
            return
        gone = [ch for ch in result.changes if ch.status == ChangeStatus.DISAPPEARED]
        boxes = np.array([ch.keyframe_box for ch in gone], np.float64).reshape(-1, 4)
        seen = rays_visible(boxes, kfr.K, kfr.pose, frame.K, frame.pose, frame.size, c.near_m, c.far_m)
        oov = []
        for ch, vis in zip(gone, seen):
            if not vis:
                ch.status = ChangeStatus.OUT_OF_VIEW
                oov.append(ch.keyframe_index)
        if oov:
            _remove_from_mask(result, kf, oov, self.model.cfg.mask_threshold)


def clip_to_image(dets: ExternalDetections, size: Tuple[int, int]) -> Tuple[ExternalDetections, int]:
    """External boxes cut to the image (``size`` = (height, width)); boxes with less than a pixel left
    inside are dropped. Returns the detections and how many were cut or dropped. Done before anything
    is allocated by box size (mask pasting interpolates over the whole box)."""
    h, w = size
    b = dets.boxes
    c = np.empty_like(b)
    c[:, 0::2] = np.clip(b[:, 0::2], 0, w)
    c[:, 1::2] = np.clip(b[:, 1::2], 0, h)
    changed = np.any(c != b, axis=1)
    if not changed.any():
        return dets, 0
    keep = np.flatnonzero((c[:, 2] - c[:, 0] >= 1) & (c[:, 3] - c[:, 1] >= 1))
    return (ExternalDetections(c[keep], [dets.class_names[i] for i in keep], dets.scores[keep]),
            int(changed.sum()))


def _rename(result: Any, live_names: Optional[List[str]], key_names: Optional[List[str]]) -> None:
    """Use the external detector's class names in the result (detections and changes)."""
    from ..model.result import Detections

    def renamed(d: Any, names: List[str]) -> Any:
        uniq = sorted(set(names))
        labels = np.array([uniq.index(n) for n in names], np.int64)
        return Detections(d.boxes, labels, d.scores, uniq or ["object"])

    if live_names is not None:
        result.live = renamed(result.live, live_names)
    if key_names is not None:
        result.keyframe = renamed(result.keyframe, key_names)
    for ch in result.changes:
        if ch.live_index >= 0 and live_names is not None:
            ch.live_class = live_names[ch.live_index]
        if ch.keyframe_index >= 0 and key_names is not None:
            ch.keyframe_class = key_names[ch.keyframe_index]


def _remove_from_mask(result: Any, kf: Keyframe, indices: List[int], thr: float) -> None:
    """Clear the OUT_OF_VIEW objects' own mask pixels, keeping pixels another unmatched
    keyframe object also covers."""
    import torch

    from ..model.masks import paste_masks
    from ..model.status import ChangeStatus

    ev = kf.encoded
    idx = torch.as_tensor(indices, dtype=torch.long)
    gone = paste_masks(ev.alpha[idx], ev.boxes[idx], ev.image_size, thr) > 0
    keep_idx = [c.keyframe_index for c in result.changes
                if c.status in (ChangeStatus.DISAPPEARED, ChangeStatus.CHANGED) and c.keyframe_index >= 0]
    if keep_idx:
        k = torch.as_tensor(keep_idx, dtype=torch.long)
        gone &= ~(paste_masks(ev.alpha[k], ev.boxes[k], ev.image_size, thr) > 0)
    result.keyframe_mask[gone] = 0


__all__ = ["ChangePipeline", "DETECTION_SOURCES", "ENCODING_SETTINGS",
           "clip_to_image", "ExternalDetections", "Frame", "KeyframeInfo", "LiveEncoding",
           "PipelineConfig", "PipelineOutput", "PipelineResult"]
