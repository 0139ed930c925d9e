"""OBJ-CDNet: detector -> object attention -> object graphs -> EGMNet -> change network.

One ``nn.Module``: ``forward(pairs)`` returns the training losses (detector +
L_gm + L_cd, summed unweighted), ``infer(live, keyframe, F)`` a ``ChangeResult``.
The keyframe side can be encoded once (``encode``) and reused for many live frames.
View 0 / graph G1 is always the map keyframe, view 1 / G2 the live frame; F has
``x_live^T F x_keyframe = 0``.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor, nn

from .attention import ObjectAttention
from .change_net import build_change_net, pair_inputs, roi_pixels
from .config import ModelConfig
from .detector import DetectorPass, ObjectDetector
from .graphs import build_graph
from .gate import gate_loss, gate_targets
from .losses import change_loss, dustbin_matching_loss, graph_matching_loss
from .masks import paste_masks
from .matching import GraphMatcher, MatchOutput, ObjectGraph, match_confidence, method_graph_kind, mutual_matches
from .result import ChangeResult, Detections, ObjectChange
from .settings import InferenceSettings
from .status import ChangeStatus

ImageLike = Union[np.ndarray, Tensor]


def image_to_tensor(image: ImageLike) -> Tensor:
    """HxWx3 uint8 BGR numpy (OpenCV / ROS bgr8) -> 3xHxW float RGB in [0, 1];
    a 3xHxW float tensor passes through unchanged."""
    if isinstance(image, Tensor):
        if image.ndim != 3 or image.shape[0] != 3 or not image.is_floating_point():
            raise ValueError(f"image tensors must be 3xHxW float RGB in [0, 1], got {tuple(image.shape)} "
                             f"{image.dtype}")
        return image
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"images must be HxWx3 uint8 BGR arrays, got shape {image.shape} dtype {image.dtype}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"empty image of shape {image.shape}")
    return torch.from_numpy(np.ascontiguousarray(image[:, :, ::-1].transpose(2, 0, 1))).float() / 255.0


@dataclass
class EncodedView:
    """One image's objects, RoI features O (N, C, 7, 7), attention alpha (N, 7, 7) and
    object graph; reusable (e.g. for a map keyframe) across many pairs."""

    image_size: Tuple[int, int]
    boxes: Tensor
    labels: Tensor
    scores: Tensor
    O: Tensor
    alpha: Tensor
    graph: ObjectGraph
    mask: Optional[Tensor] = None  # OBJ-CDSegNet: the mask branch's (N, 28, 28) masks for the change masks
    pixels: Optional[Tensor] = None  # change_pixels: each object's RoIAligned RGB patch (N, 3, S, S), S = change_pixel_size

    def detections(self, class_names: Sequence[str]) -> Detections:
        return Detections(self.boxes.detach().cpu().numpy().astype(np.float32),
                          self.labels.detach().cpu().numpy().astype(np.int64),
                          self.scores.detach().cpu().numpy().astype(np.float32), list(class_names))


class OBJCDNet(nn.Module):
    """The paper's OBJ-CDNet (or OBJ-CDSegNet with ``cfg.segnet``) with EGMNet matching."""

    def __init__(self, cfg: Optional[ModelConfig] = None, load_pretrained: bool = True) -> None:
        super().__init__()
        self.cfg = cfg or ModelConfig()
        self.detector = ObjectDetector(self.cfg, load_pretrained)
        C = self.detector.out_channels
        self.attention = None if self.cfg.segnet else ObjectAttention(C)
        self.matcher = GraphMatcher(C, self.cfg)
        self.change_net = build_change_net(C, self.cfg)

    # ------------------------------------------------------------------ shared
    def _encode(self, dpass: DetectorPass, index: int, boxes: Tensor, labels: Tensor,
                scores: Tensor, backbone_grad: float = 1.0, graph_kind: Optional[str] = None,
                image: Optional[Tensor] = None) -> EncodedView:
        """``image``: the 3xHxW input, needed when the change head embeds the objects' pixels."""
        boxes = boxes.float().reshape(-1, 4)
        H, W = dpass.original_sizes[index]
        O = _scale_grad(self.detector.roi_features(dpass, index, boxes), backbone_grad)
        mask = None
        if self.attention is None:
            alpha, mask = self.detector.mask_attention(dpass, index, boxes, labels)
            attended = torch.einsum("nhw,nchw->nc", alpha, O)
        else:
            alpha, attended = self.attention(O)
        centres = (boxes[:, :2] + boxes[:, 2:]) * 0.5
        node_feat = torch.cat([attended, centres / boxes.new_tensor([W, H])], 1)  # normalised coordinates
        und, directed = build_graph(centres.detach().cpu().numpy(), graph_kind or self.cfg.graph_kind)
        und_t = torch.as_tensor(und, device=boxes.device)
        union = torch.cat([torch.minimum(boxes[und_t[:, 0], :2], boxes[und_t[:, 1], :2]),
                           torch.maximum(boxes[und_t[:, 0], 2:], boxes[und_t[:, 1], 2:])], 1)
        h = _scale_grad(self.detector.roi_features(dpass, index, union), backbone_grad).mean((2, 3))  # union box
        graph = ObjectGraph(boxes, node_feat, torch.as_tensor(directed, device=boxes.device), torch.cat([h, h], 0),
                            appearance=attended)
        pixels = None
        if self.cfg.change_pixels:
            if image is None:
                raise ValueError("this model's change head embeds the objects' pixels: _encode needs the image")
            pixels = roi_pixels(image, boxes, self.cfg.change_pixel_size)
        return EncodedView((H, W), boxes, labels.long().reshape(-1), scores.float().reshape(-1), O, alpha, graph, mask,
                           pixels)

    def _matching_losses(self, out: MatchOutput, matches: Tensor) -> Tuple[Tensor, Tensor]:
        """(L_gm, L_gate); the dustbin variant's NLL replaces both."""
        if out.log_assignment is not None:
            return dustbin_matching_loss(out.log_assignment, matches), out.S.sum() * 0.0
        n, m = out.S.shape
        pos, neg = gate_targets(n, m, matches, out.gate_logits, self.cfg.gate_negatives)
        return graph_matching_loss(out.S, matches, self.cfg.tau), gate_loss(out.gate_logits, pos, neg)

    def _graph_boxes(self, boxes: Tensor, labels: Tensor, size: Tuple[int, int],
                     rng: np.random.Generator) -> Tuple[Tensor, Tensor]:
        """Training graph boxes: ground truth jittered by ``train_box_jitter`` of the box size,
        with ``train_false_positives`` random boxes appended (unmatched), like detections."""
        cfg = self.cfg
        H, W = size
        b = jitter_boxes(boxes, size, cfg.train_box_jitter, rng)
        k = int(rng.poisson(cfg.train_false_positives)) if cfg.train_false_positives > 0 else 0
        if k == 0:
            return b, labels
        if len(boxes):
            wh = (boxes[:, 2:] - boxes[:, :2])[torch.as_tensor(rng.integers(0, len(boxes), k))]
        else:
            wh = torch.as_tensor(rng.uniform(8, 0.3 * min(H, W), (k, 2)), dtype=torch.float32)
        x0 = torch.as_tensor(rng.uniform(0, 1, k), dtype=torch.float32) * (W - wh[:, 0]).clamp_min(0)
        y0 = torch.as_tensor(rng.uniform(0, 1, k), dtype=torch.float32) * (H - wh[:, 1]).clamp_min(0)
        fp = torch.stack([x0, y0, x0 + wh[:, 0], y0 + wh[:, 1]], 1)
        fl = torch.as_tensor(rng.integers(0, len(cfg.classes), k), dtype=torch.long)
        return torch.cat([b, fp]), torch.cat([labels, fl])

    def param_groups(self, detector_lr: float = 1e-3, matching_lr: float = 5e-4,
                     change_lr: float = 5e-3) -> list:
        """Adam parameter groups with the paper's learning rates (section 5.1): detection
        network incl. object attention, graph matching network, change detection network."""
        det = list(self.detector.parameters()) + (list(self.attention.parameters()) if self.attention else [])
        return [{"params": det, "lr": detector_lr, "name": "detector"},
                {"params": list(self.matcher.parameters()), "lr": matching_lr, "name": "matching"},
                {"params": list(self.change_net.parameters()), "lr": change_lr, "name": "change"}]

    # ------------------------------------------------------------------ training
    def forward(self, pairs: Sequence[Mapping[str, Tensor]], backbone_grad: float = 1.0,
                seed: Optional[int] = None) -> Dict[str, Tensor]:
        """Training losses for a batch of pairs (call in ``train()`` mode).

        Each pair: ``keyframe_image``, ``live_image`` (3xHxW float RGB [0, 1]);
        ``keyframe_boxes``/``live_boxes`` (N, 4) xyxy pixels; ``keyframe_labels``/
        ``live_labels`` (N,) 0-based class indices; ``F`` (3, 3); ``matches`` (K, 2)
        ground-truth (keyframe index, live index); ``unchanged`` (K,) 1 = not changed;
        with ``segnet`` also ``keyframe_masks``/``live_masks`` (N, H, W) instance masks.
        Graphs are built on the ground-truth boxes, jittered and with injected false
        positives as the config says (``seed`` fixes that noise); the change loss uses
        the ground-truth matching (section 5.1). ``backbone_grad`` scales the gradient
        that the matching and change losses send into the detector features (0 during a
        detector warm-up). Returns every loss and their sum ``loss``.
        """
        if not pairs:
            raise ValueError("empty batch")
        images, targets = [], []
        for p in pairs:
            for side in ("keyframe", "live"):
                images.append(image_to_tensor(p[f"{side}_image"]))
                t = {"boxes": torch.as_tensor(p[f"{side}_boxes"], dtype=torch.float32).reshape(-1, 4),
                     "labels": torch.as_tensor(p[f"{side}_labels"], dtype=torch.long).reshape(-1)}
                if self.cfg.segnet:
                    if f"{side}_masks" not in p:
                        raise ValueError(f"OBJ-CDSegNet training needs instance masks: pair has no {side}_masks")
                    t["masks"] = torch.as_tensor(p[f"{side}_masks"], dtype=torch.uint8)
                targets.append(t)
        dpass = self.detector(images, targets)
        losses = dict(dpass.losses)
        rng = np.random.default_rng(seed)
        gm, gate, cd = [], [], []
        for k, p in enumerate(pairs):
            views = []
            for s in (0, 1):
                t = targets[2 * k + s]
                b, lab = self._graph_boxes(t["boxes"], t["labels"], dpass.original_sizes[2 * k + s], rng)
                views.append(self._encode(dpass, 2 * k + s, b, lab, torch.ones(len(lab)), backbone_grad,
                                          image=images[2 * k + s]))
            F = p.get("F")
            H = p.get("H") if float(p.get("baseline", float("inf"))) <= self.cfg.homography_max_baseline else None
            out = self.matcher(views[0].graph, views[1].graph, None if F is None else torch.as_tensor(F),
                               None if H is None else torch.as_tensor(H))
            matches = torch.as_tensor(p["matches"], dtype=torch.long).reshape(-1, 2)
            l_gm, l_gate = self._matching_losses(out, matches)
            gm.append(l_gm)
            gate.append(l_gate)
            ch = self.change_net(*_paired(views[0], views[1], matches))
            cd.append(change_loss(self.change_net, ch, torch.as_tensor(p["unchanged"]).reshape(-1), self.cfg.margin))
        losses["loss_gm"] = torch.stack(gm).mean()
        losses["loss_gate"] = torch.stack(gate).mean()
        losses["loss_cd"] = torch.stack(cd).mean()
        losses["loss"] = sum(losses.values())
        return losses

    # ------------------------------------------------------------------ inference
    @contextlib.contextmanager
    def _eval(self) -> Iterator[None]:
        """Eval mode and no gradients for one inference call. A model already in eval mode (the
        node, replay) is left as it is: ``train(False)`` walks and re-sets every module, which cost
        13 ms per call on this machine, several calls per frame."""
        if not any(m.training for m in self.modules()):
            with torch.no_grad():
                yield
            return
        was = self.training
        self.eval()
        try:
            with torch.no_grad():
                yield
        finally:
            self.train(was)

    def settings(self) -> InferenceSettings:
        """The model file's own inference settings (what ``settings=None`` means)."""
        return InferenceSettings.of(self.cfg)

    def encode(self, image: ImageLike, boxes: Optional[np.ndarray] = None, labels: Optional[np.ndarray] = None,
               scores: Optional[np.ndarray] = None, settings: Optional[InferenceSettings] = None) -> EncodedView:
        """Detect (or take the given ``boxes``, (N, 4) xyxy pixels) and encode one image;
        ``settings`` (None: the model's own) give the detector's score threshold and max objects and,
        through the matching method, the kind of object graph."""
        opts = settings or self.settings()
        with self._eval():
            x = image_to_tensor(image)
            dpass = self.detector([x], detect=boxes is None, score_threshold=opts.score_threshold,
                                  max_detections=opts.max_objects)
            if boxes is None:
                d = dpass.detections[0]
                b, l, s = d["boxes"], d["labels"], d["scores"]
            else:
                b, l, s = self._given_boxes(boxes, labels, scores)
            return self._encode(dpass, 0, b, l, s, graph_kind=method_graph_kind(opts.method), image=x)

    def encode_several(self, image: ImageLike, box_sets: Sequence[Union[float, Tuple[Any, Any, Any]]],
                       settings: Optional[InferenceSettings] = None) -> List[EncodedView]:
        """Several encodings of one image from ONE backbone pass (``objcd eval``: ground-truth boxes,
        detections at two thresholds): the detections at ``settings``' score threshold first, then one
        view per ``box_sets`` entry: ``(boxes, labels, scores)`` given (labels / scores may be None),
        or a float t: the detections with a score >= t. Each view equals its own ``encode`` call."""
        opts = settings or self.settings()
        kind = method_graph_kind(opts.method)
        with self._eval():
            x = image_to_tensor(image)
            dpass = self.detector([x], detect=True, score_threshold=opts.score_threshold,
                                  max_detections=opts.max_objects)
            d = dpass.detections[0]
            views = [self._encode(dpass, 0, d["boxes"], d["labels"], d["scores"], graph_kind=kind, image=x)]
            for entry in box_sets:
                if isinstance(entry, (int, float)):
                    keep = d["scores"] >= float(entry)
                    b, l, s = d["boxes"][keep], d["labels"][keep], d["scores"][keep]
                else:
                    b, l, s = self._given_boxes(*entry)
                views.append(self._encode(dpass, 0, b, l, s, graph_kind=kind, image=x))
            return views

    def _given_boxes(self, boxes: Any, labels: Any = None, scores: Any = None) -> Tuple[Tensor, Tensor, Tensor]:
        """Given (N, 4) xyxy boxes with optional labels (default 0) and scores (default 1) as tensors, checked."""
        b = torch.as_tensor(np.asarray(boxes, np.float32)).reshape(-1, 4)
        l = torch.zeros(len(b), dtype=torch.long) if labels is None else torch.as_tensor(labels).long()
        s = torch.ones(len(b)) if scores is None else torch.as_tensor(scores).float()
        if len(l) != len(b) or len(s) != len(b):
            raise ValueError(f"{len(b)} boxes but {len(l)} labels and {len(s)} scores")
        if len(l) and (l.min() < 0 or l.max() >= len(self.cfg.classes)):
            raise ValueError(f"labels must index the {len(self.cfg.classes)} classes")
        return b, l, s

    def infer(self, live_image: Union[ImageLike, EncodedView], keyframe: Union[ImageLike, EncodedView],
              F: Optional[np.ndarray], H: Optional[np.ndarray] = None,
              settings: Optional[InferenceSettings] = None) -> ChangeResult:
        """Changes between a live frame and a map keyframe (image or its ``encode`` result).

        F (3, 3) with ``x_live^T F x_keyframe = 0``; None disables the epipolar term.
        ``H`` (3, 3): the rotation homography keyframe -> live pixels, for the optional
        position prior (pass it when the poses are known and the baseline is small, see
        ``objcd_ros.geometry.homography.rotation_homography``); ignored unless ``position_prior: homography``.
        ``settings`` (None: the model's own): thresholds and matching method of this call.
        """
        s = settings or self.settings()
        lv = live_image if isinstance(live_image, EncodedView) else self.encode(live_image, settings=s)
        kv = keyframe if isinstance(keyframe, EncodedView) else self.encode(keyframe, settings=s)
        with self._eval():
            return self._compare(kv, lv, F, H, s)

    def _compare(self, kv: EncodedView, lv: EncodedView, F: Optional[np.ndarray],
                 H: Optional[np.ndarray], s: InferenceSettings) -> ChangeResult:
        Ft = None if F is None else torch.as_tensor(np.asarray(F, np.float64))
        Ht = None if H is None else torch.as_tensor(np.asarray(H, np.float64))
        out = self.matcher(kv.graph, lv.graph, Ft, Ht, method=s.method, mu=s.mu)
        pairs, conf = self._match(out, s)
        ch = self.change_net(*_paired(kv, lv, pairs))
        score = ch.score(self.cfg.change_score)
        changed = score > s.change_threshold
        kd, ld = kv.detections(self.cfg.classes), lv.detections(self.cfg.classes)
        live_mask, key_mask = self._masks(kv, lv, pairs, changed, ch)
        return ChangeResult(
            live=ld, keyframe=kd, S=out.S.detach().cpu().numpy(), matches=pairs.cpu().numpy().astype(np.int64),
            match_confidence=conf.cpu().numpy().astype(np.float32),
            distances=ch.distance.cpu().numpy().astype(np.float32),
            change_scores=score.cpu().numpy().astype(np.float32),
            changes=self._changes(kd, ld, pairs, conf, ch.distance, changed, score), live_mask=live_mask,
            keyframe_mask=key_mask, method=s.method,
            extras={} if out.P is None else {"P": out.P.detach().cpu().numpy()})

    def _match(self, out: MatchOutput, s: InferenceSettings) -> Tuple[Tensor, Tensor]:
        """Mutual-argmax pairs on S whose confidence clears the threshold, and that confidence."""
        cfg = self.cfg
        if cfg.normalization == "sinkhorn_dustbin":  # S is already an assignment probability
            return mutual_matches(out.S, s.sinkhorn_threshold)
        scores = out.S if out.A is None else out.A
        return mutual_matches(scores, s.gamma, match_confidence(out.S, cfg.confidence, cfg.tau, out.P))

    @staticmethod
    def _changes(kd: Detections, ld: Detections, pairs: Tensor, conf: Tensor, dist: Tensor,
                 changed: Tensor, score: Optional[Tensor] = None) -> list:
        """One ObjectChange per live object (in order), then one per unmatched keyframe object."""
        by_live = {int(j): k for k, j in enumerate(pairs[:, 1].tolist())}
        matched_key = set(pairs[:, 0].tolist())
        changes = []
        for j in range(len(ld)):
            k = by_live.get(j)
            if k is None:
                changes.append(ObjectChange(status=ChangeStatus.APPEARED, live_index=j, keyframe_index=-1,
                                            live_box=ld.boxes[j], keyframe_box=None, live_class=ld.name(j),
                                            keyframe_class=None, live_score=float(ld.scores[j]),
                                            keyframe_score=None, confidence=0.0, distance=float("nan")))
                continue
            i = int(pairs[k, 0])
            changes.append(ObjectChange(
                status=ChangeStatus.CHANGED if bool(changed[k]) else ChangeStatus.UNCHANGED, live_index=j,
                keyframe_index=i, live_box=ld.boxes[j], keyframe_box=kd.boxes[i], live_class=ld.name(j),
                keyframe_class=kd.name(i), live_score=float(ld.scores[j]), keyframe_score=float(kd.scores[i]),
                confidence=float(conf[k]), distance=float(dist[k]),
                change_score=float(dist[k] if score is None else score[k])))
        for i in range(len(kd)):
            if i not in matched_key:
                changes.append(ObjectChange(status=ChangeStatus.DISAPPEARED, live_index=-1, keyframe_index=i,
                                            live_box=None, keyframe_box=kd.boxes[i], live_class=None,
                                            keyframe_class=kd.name(i), live_score=None,
                                            keyframe_score=float(kd.scores[i]), confidence=0.0,
                                            distance=float("nan")))
        return changes

    def _masks(self, kv: EncodedView, lv: EncodedView, pairs: Tensor, changed: Tensor,
               ch) -> Tuple[np.ndarray, np.ndarray]:
        """(live, keyframe) change masks: m = alpha * beta for changed pairs, alpha for unmatched objects."""
        ck = changed.nonzero().flatten()
        ml, mk = set(pairs[:, 1].tolist()), set(pairs[:, 0].tolist())
        un_l = torch.tensor([j for j in range(len(lv.boxes)) if j not in ml], dtype=torch.long)
        un_k = torch.tensor([i for i in range(len(kv.boxes)) if i not in mk], dtype=torch.long)
        live_maps = torch.cat([_object_maps(lv, pairs[ck, 1], ch.beta2[ck]), _object_maps(lv, un_l)])
        live_boxes = torch.cat([lv.boxes[pairs[ck, 1]], lv.boxes[un_l]])
        key_maps = torch.cat([_object_maps(kv, pairs[ck, 0], ch.beta1[ck]), _object_maps(kv, un_k)])
        key_boxes = torch.cat([kv.boxes[pairs[ck, 0]], kv.boxes[un_k]])
        t = self.cfg.mask_threshold
        return (paste_masks(live_maps, live_boxes, lv.image_size, t),
                paste_masks(key_maps, key_boxes, kv.image_size, t))


def _object_maps(view: EncodedView, idx: Tensor, beta: Optional[Tensor] = None) -> Tensor:
    """Per-object mask maps: alpha (7x7) or, with OBJ-CDSegNet, the 28x28 mask; times the
    change attention beta (upsampled to the map's size) for changed pairs."""
    maps = view.alpha[idx] if view.mask is None else view.mask[idx]
    if beta is not None and len(idx):
        if beta.shape[-2:] != maps.shape[-2:]:
            beta = torch.nn.functional.interpolate(beta[:, None], size=maps.shape[-2:], mode="bilinear",
                                                   align_corners=False)[:, 0]
        maps = maps * beta
    return maps


def jitter_boxes(boxes: Tensor, size: Tuple[int, int], sigma: float, rng: np.random.Generator) -> Tensor:
    """Boxes moved by N(0, sigma * box size) per coordinate, clamped into the (H, W) image, at least 1 px."""
    H, W = size
    b = boxes.clone()
    if sigma <= 0 or not len(b):
        return b
    wh = (b[:, 2:] - b[:, :2]).clamp_min(1.0).repeat(1, 2)
    b = b + torch.as_tensor(rng.normal(0, sigma, b.shape), dtype=b.dtype) * wh
    b = torch.stack([b[:, 0].clamp(0, W - 1), b[:, 1].clamp(0, H - 1), b[:, 2].clamp(1, W), b[:, 3].clamp(1, H)], 1)
    b[:, 2:] = torch.maximum(b[:, 2:], b[:, :2] + 1.0)
    return b


def _paired(kv: EncodedView, lv: EncodedView, pairs: Tensor) -> tuple:
    """The change head's inputs for (keyframe, live) index pairs: (O1, O2, pixels1, pixels2, boxes1, boxes2)."""
    return pair_inputs((kv.O, kv.pixels, kv.boxes), pairs[:, 0], (lv.O, lv.pixels, lv.boxes), pairs[:, 1])


def _scale_grad(x: Tensor, scale: float) -> Tensor:
    """x in the forward pass; its gradient multiplied by ``scale`` (0 detaches)."""
    if scale >= 1.0:
        return x
    if scale <= 0.0:
        return x.detach()
    return x * scale + x.detach() * (1.0 - scale)
