"""Offline replay speed: frames per second of ``objcd replay`` over the demo drive
(640x360, 10 Hz) with the default model, against the drive's recorded rate.

Baseline (same run): the drive's recorded rate (10 frames/s): a ratio >= 1 is faster
than real time. Also prints the pipeline's own time per frame (ChangePipeline.process)
so the replay overhead (reading, converting, serializing, writing) is visible, for the
model's own detector and for the external (ground-truth) boxes. Run:
    PYTHONPATH=. python bench/replay.py [--frames 40] [--threads 1] [--model M.safetensors] [--only-model-detector]
"""
from __future__ import annotations

import argparse
import os
import tempfile
from dataclasses import replace
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="drive frames (default 40, as the demo)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on this shared 2-core machine 2 threads were 2-7x slower)")
    ap.add_argument("--no-debug-image", action="store_true", help="do not render/write debug_image")
    ap.add_argument("--model", default="", help="model .safetensors (its .yaml beside it; default: the shipped model)")
    ap.add_argument("--only-model-detector", action="store_true", help="skip the two external-boxes runs")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    import torch

    torch.set_num_threads(a.threads)
    import cv2

    cv2.setNumThreads(a.threads)
    from objcd_ros.pipeline import load_model
    from objcd_ros.demo.bags import DEMO_BAG, ensure_demo_bags
    from objcd_ros.replay.offline import ReplayOptions, replay

    cfg = replace(DEMO_BAG, live_frames=a.frames)
    with tempfile.TemporaryDirectory() as tmp:
        bags = ensure_demo_bags(Path(tmp) / "bags", cfg)
        lm = load_model(a.model, warn=lambda s: None)
        c = lm.model.cfg
        print(f"model: {lm.source} (method {c.method}, detector input {c.min_size}-{c.max_size} px, RPN proposals "
              f"{c.rpn_post_nms_test or 'default'}); torch threads {a.threads}; drive "
              f"{cfg.width}x{cfg.height}, {cfg.live_frames} frames at 10 Hz; load average {os.getloadavg()[0]:.1f}")
        rows = []
        ext = {"detection_source": "external", "map_detections_topic": "/map/camera/detections"}
        runs = (("model detector", {}, ""), ("external boxes", ext, "/camera/detections"),
                ("external + enn", dict(ext, method="enn"), "/camera/detections"))
        for name, over, dets in runs[:1] if a.only_model_detector else runs:
            over = dict(over, publish_debug_image=not a.no_debug_image)
            # warm-up run (first-call costs: torch kernels, texture caches), then the measured one
            for i in range(2):
                s = replay(ReplayOptions(drive=str(bags["drive"]), map=str(bags["map"]),
                                         out=str(Path(tmp) / f"out_{len(rows)}_{i}"), model=lm.model,
                                         detections_topic=dets, overrides=over,
                                         report=str(Path(tmp) / "r.jsonl")), progress=False)
            fps = s.frames_read / s.loop_s
            recorded = (s.frames_read - 1) / s.drive_span_s if s.drive_span_s else float("nan")
            d = s.as_dict()
            rows.append((name, fps, recorded, d["ms_per_frame_mean"], 1000 * s.loop_s / s.frames_read,
                         sum(s.statuses.values()) / max(1, s.processed)))
        print(f"{'detections':<16}{'frames/s':>9}{'recorded':>10}{'ratio':>7}{'pipeline ms':>13}{'replay ms':>11}"
              f"{'overhead':>10}{'objects/frame':>15}")
        for name, fps, rec, pipe_ms, rep_ms, objs in rows:
            print(f"{name:<16}{fps:>9.2f}{rec:>10.1f}{fps / rec:>7.2f}{pipe_ms:>13.0f}{rep_ms:>11.0f}"
                  f"{rep_ms / pipe_ms:>10.2f}{objs:>15.1f}")
        print(f"ratio = replay frames/s / recorded frames/s (>= 1: faster than real time); overhead = replay ms / "
              f"pipeline ms per frame (reading, converting, debug image, serializing, writing); load average now "
              f"{os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
