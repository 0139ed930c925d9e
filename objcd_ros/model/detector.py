"""Object detection network: torchvision Faster R-CNN (or Mask R-CNN) with FPN.

Besides detections and torchvision's losses, it exposes the FPN feature maps of a
pass so that RoIAlign 7x7 (the box head's own pooler, on the maps that feed the
last layers) gives the per-object feature volume O for *any* boxes: detected ones
at inference, ground-truth ones in training.
"""
from __future__ import annotations

import contextlib
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as Fn
from torch import Tensor, nn
from torchvision.models.detection import FasterRCNN, MaskRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.ops import MultiScaleRoIAlign, nms

from .backbones import build_backbone
from .config import ModelConfig


@dataclass
class DetectorPass:
    """One batched pass: FPN features, resized and original image sizes, detections
    (original pixel coordinates, labels 0-based into the class list) and losses."""

    features: "OrderedDict[str, Tensor]"
    image_sizes: List[Tuple[int, int]]
    original_sizes: List[Tuple[int, int]]
    detections: List[Dict[str, Tensor]] = field(default_factory=list)
    losses: Dict[str, Tensor] = field(default_factory=dict)

    def scale_boxes(self, index: int, boxes: Tensor) -> Tensor:
        """Boxes of image ``index`` from original to resized (network input) pixels."""
        (h, w), (h0, w0) = self.image_sizes[index], self.original_sizes[index]
        s = boxes.new_tensor([w / w0, h / h0, w / w0, h / h0])
        return boxes * s


SMALL_HEADS = ("tiny", "mobilenet_v2_imagenet")  # 256-wide box head, fewer proposals (CPU-sized)


def build_rcnn(cfg: ModelConfig, load_pretrained: bool = True) -> nn.Module:
    """The torchvision detector for a config (num_classes = len(classes) + background)."""
    backbone, sizes, ratios = build_backbone(cfg.backbone, tiny_channels=cfg.tiny_channels,
                                             tiny_fpn_channels=cfg.tiny_fpn_channels,
                                             load_pretrained=load_pretrained)
    C = backbone.out_channels
    num_classes = len(cfg.classes) + 1
    kw = dict(min_size=cfg.min_size, max_size=cfg.max_size, box_score_thresh=cfg.score_threshold,
              box_detections_per_img=cfg.detections_per_image,
              rpn_anchor_generator=AnchorGenerator(sizes, ratios))
    names = [str(k) for k in range(len(sizes) - 1)]  # pooled levels (not the extra "pool")
    kw["box_roi_pool"] = MultiScaleRoIAlign(names, output_size=7, sampling_ratio=2)
    if cfg.backbone in SMALL_HEADS:
        rep = 256
        kw.update(box_head=TwoMLPHead(C * 49, rep), box_predictor=FastRCNNPredictor(rep, num_classes),
                  rpn_pre_nms_top_n_train=600, rpn_post_nms_top_n_train=300,
                  rpn_pre_nms_top_n_test=cfg.rpn_pre_nms_test or 300,
                  rpn_post_nms_top_n_test=cfg.rpn_post_nms_test or 100, box_batch_size_per_image=128)
        kw["num_classes"] = None
    else:
        kw.update(num_classes=num_classes, rpn_post_nms_top_n_test=cfg.proposals)
    if cfg.segnet:
        kw["mask_roi_pool"] = MultiScaleRoIAlign(names, output_size=14, sampling_ratio=2)
        if cfg.backbone in SMALL_HEADS:
            kw["mask_head"] = MaskRCNNHeads(C, (C, C), 1)
            kw["mask_predictor"] = MaskRCNNPredictor(C, C, num_classes)
        return MaskRCNN(backbone, **kw)
    return FasterRCNN(backbone, **kw)


def suppress_across_classes(det: Dict[str, Tensor], iou: float) -> Dict[str, Tensor]:
    """Drop every detection that overlaps a higher-scoring one by more than ``iou``, whatever
    their classes (torchvision's NMS is per class); ``iou <= 0`` returns ``det`` unchanged."""
    if iou <= 0 or len(det["boxes"]) < 2:
        return det
    keep = nms(det["boxes"], det["scores"], float(iou))  # sorted by score, like torchvision's output
    return {k: v[keep] for k, v in det.items()}


class ObjectDetector(nn.Module):
    """Faster R-CNN (Mask R-CNN for OBJ-CDSegNet) with feature access for given boxes."""

    def __init__(self, cfg: ModelConfig, load_pretrained: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        self.rcnn = build_rcnn(cfg, load_pretrained)
        self.out_channels: int = self.rcnn.backbone.out_channels
        self._lock = threading.RLock()

    def forward(self, images: Sequence[Tensor], targets: Optional[Sequence[Dict[str, Tensor]]] = None,
                detect: bool = True, score_threshold: Optional[float] = None,
                max_detections: Optional[int] = None) -> DetectorPass:
        """Run the detector on CHW float RGB images in [0, 1].

        ``targets`` (training): per image ``boxes`` (N, 4) xyxy pixels and ``labels``
        (N,) 0-based class indices. ``detect=False`` skips RPN and box heads
        (features only, e.g. when boxes are given at inference). ``score_threshold`` /
        ``max_detections``: this call's detection limits (None: the config's).
        """
        with self._limits(score_threshold, max_detections):
            return self._forward(images, targets, detect)

    @contextlib.contextmanager
    def _limits(self, score_threshold: Optional[float], max_detections: Optional[int]) -> Iterator[None]:
        """torchvision's RoIHeads read their limits from attributes: set them for one call
        (under a lock, so concurrent callers with other limits wait), then the config's again."""
        rh = self.rcnn.roi_heads
        with self._lock:
            rh.score_thresh = self.cfg.score_threshold if score_threshold is None else float(score_threshold)
            rh.detections_per_img = self.cfg.detections_per_image if max_detections is None else int(max_detections)
            try:
                yield
            finally:
                rh.score_thresh, rh.detections_per_img = self.cfg.score_threshold, self.cfg.detections_per_image

    def _forward(self, images: Sequence[Tensor], targets: Optional[Sequence[Dict[str, Tensor]]],
                 detect: bool) -> DetectorPass:
        images = list(images)
        original = [(int(im.shape[-2]), int(im.shape[-1])) for im in images]
        tv_targets = None
        if targets is not None:
            tv_targets = []
            for t in targets:
                d = {"boxes": t["boxes"].float().reshape(-1, 4), "labels": t["labels"].long() + 1}
                if "masks" in t:
                    d["masks"] = t["masks"]
                tv_targets.append(d)
        if self.training and tv_targets is None:
            raise ValueError("the detector needs targets in training mode")
        batch, tv_targets = self.rcnn.transform(images, tv_targets)
        x = batch.tensors
        if not self.training:  # channels-last: the same convolutions, 1.3-1.45x faster on this CPU (issue 16)
            x = x.contiguous(memory_format=torch.channels_last)
        features = self.rcnn.backbone(x)
        out = DetectorPass(features, [tuple(s) for s in batch.image_sizes], original)
        if not (detect or self.training):
            return out
        proposals, rpn_losses = self.rcnn.rpn(batch, features, tv_targets)
        dets, head_losses = self.rcnn.roi_heads(features, proposals, batch.image_sizes, tv_targets)
        out.losses = {**rpn_losses, **head_losses}
        if not self.training:
            dets = self.rcnn.transform.postprocess(dets, batch.image_sizes, original)
            out.detections = [suppress_across_classes({"boxes": d["boxes"], "labels": d["labels"] - 1,
                                                       "scores": d["scores"]}, self.cfg.class_agnostic_nms)
                              for d in dets]
        return out

    def roi_features(self, dpass: DetectorPass, index: int, boxes: Tensor, output_size: int = 7) -> Tensor:
        """RoIAlign of image ``index``'s boxes (original pixels): (N, C, 7, 7)."""
        pool = self.rcnn.roi_heads.box_roi_pool
        if boxes.shape[0] == 0:
            return next(iter(dpass.features.values())).new_zeros((0, self.out_channels, output_size, output_size))
        feats = OrderedDict((k, v[index:index + 1]) for k, v in dpass.features.items())
        return pool(feats, [dpass.scale_boxes(index, boxes.float())], [dpass.image_sizes[index]])

    def mask_attention(self, dpass: DetectorPass, index: int, boxes: Tensor, labels: Tensor,
                       size: int = 7) -> Tuple[Tensor, Tensor]:
        """OBJ-CDSegNet: the mask branch's mask of each box's class.

        Returns (alpha, mask): alpha (N, size, size) pooled to the RoI grid and
        normalised to sum 1 (the replacement of the object attention, for pooling the
        7x7 features) and the mask at its own resolution (N, 28, 28) in [0, 1], which
        the change masks use (pooling it to 7x7 would throw the finer mask away).
        """
        rh = self.rcnn.roi_heads
        if not rh.has_mask():
            raise ValueError("mask attention needs the Mask R-CNN detector (segnet: true)")
        if boxes.shape[0] == 0:
            return boxes.new_zeros((0, size, size)), boxes.new_zeros((0, 28, 28))
        feats = OrderedDict((k, v[index:index + 1]) for k, v in dpass.features.items())
        x = rh.mask_roi_pool(feats, [dpass.scale_boxes(index, boxes.float())], [dpass.image_sizes[index]])
        logits = rh.mask_predictor(rh.mask_head(x))  # (N, classes, 28, 28)
        full = torch.sigmoid(logits[torch.arange(len(labels)), labels.long() + 1])
        m = Fn.adaptive_avg_pool2d(full[:, None], size)[:, 0]
        return m / m.sum((1, 2), keepdim=True).clamp_min(1e-12), full
