"""Offline replay speed: frames per second of ``objcd replay`` over the demo drive
(640x360, 10 Hz) with the default model, against the drive's recorded rate.

Baseline (same run): the drive's recorded rate (10 frames/s): a ratio >= 1 is faster
than real time. Also prints the pipeline's own time per frame (ChangePipeline.process)
so the replay overhead (reading, converting, serializing, writing) is visible, for the
model's own detector and for the external (ground-truth) boxes. Run:
    PYTHONPATH=. python bench/replay.py [--frames 40] [--threads 1] [--model M.safetensors] [--only-model-detector]
        [--encode-ahead N [--rounds R]]
With ``--encode-ahead N`` each detection setting is also replayed with a second thread reading, decoding and
encoding up to N frames ahead, in turns with the serial replay; it prints the frames/s ratio and whether the
report records are identical. "pipeline ms" is then the replay thread's part (the encode ran ahead); "CPU ms"
is the process's CPU time per frame (both threads).
"""
from __future__ import annotations

import argparse
import os
import tempfile
from dataclasses import replace
from pathlib import Path


def _cpu() -> tuple:
    """(CPU seconds of this process, of its finished children: the --encode-ahead encoder process)."""
    t = os.times()
    return t.user + t.system, t.children_user + t.children_system


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="drive frames (default 40, as the demo)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on this shared 2-core machine 2 threads were 2-7x slower)")
    ap.add_argument("--no-debug-image", action="store_true", help="do not render/write debug_image")
    ap.add_argument("--model", default="", help="model .safetensors (its .yaml beside it; default: the shipped model)")
    ap.add_argument("--only-model-detector", action="store_true", help="skip the two external-boxes runs")
    ap.add_argument("--encode-ahead", type=int, default=0, metavar="N",
                    help="also replay with --encode-ahead N (a second thread), in turns with the serial replay")
    ap.add_argument("--encode-worker", default="process", choices=("process", "thread"),
                    help="with --encode-ahead: a forked process (default) or a thread")
    ap.add_argument("--rounds", type=int, default=1, help="measured runs of each (in turns; default 1)")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    import numpy as np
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
        modes = [0] + ([a.encode_ahead] if a.encode_ahead > 0 else [])
        for name, over, dets in runs[:1] if a.only_model_detector else runs:
            over = dict(over, publish_debug_image=not a.no_debug_image)
            # warm-up run (first-call costs: torch kernels, texture caches), then the measured ones, the modes
            # in turns (each goes first in turn)
            got = {m: [] for m in modes}
            reports = {}
            for i in range(1 + a.rounds):
                for m in (modes if i % 2 else modes[::-1]):
                    rep = Path(tmp) / f"r_{len(rows)}_{i}_{m}.jsonl"
                    c0 = _cpu()
                    s = replay(ReplayOptions(drive=str(bags["drive"]), map=str(bags["map"]),
                                             out=str(Path(tmp) / f"out_{len(rows)}_{i}_{m}"), model=lm.model,
                                             detections_topic=dets, overrides=over, report=str(rep),
                                             encode_ahead=m, encode_worker=a.encode_worker), progress=False)
                    cpu = tuple(b - a for a, b in zip(c0, _cpu()))
                    reports[m] = rep.read_text().splitlines()[1:]  # the records (the header names the output)
                    if i:
                        got[m].append((s, cpu))
            for m in modes:
                fps = float(np.median([s.frames_read / s.loop_s for s, _ in got[m]]))
                s = got[m][0][0]
                recorded = (s.frames_read - 1) / s.drive_span_s if s.drive_span_s else float("nan")
                pipe_ms = float(np.median([s.as_dict()["ms_per_frame_mean"] for s, _ in got[m]]))
                cpu_ms = float(np.median([1000 * sum(c) / s.frames_read for s, c in got[m]]))
                # the busier of the replay process and the encoder process: the frame time with two free cores
                crit_ms = float(np.median([1000 * max(c) / s.frames_read for s, c in got[m]]))
                label = name + (f", ahead {m} {a.encode_worker}" if m else "")
                rows.append((label, fps, recorded, pipe_ms, 1000 / fps, sum(s.statuses.values()) / max(1, s.processed),
                             cpu_ms, crit_ms))
            if len(modes) > 1:
                same = reports[modes[0]] == reports[modes[1]]
                print(f"{name}: --encode-ahead {modes[1]} / serial frames/s {rows[-1][1] / rows[-2][1]:.2f} "
                      f"({a.rounds} run(s) each, in turns); report records {'identical' if same else 'DIFFERENT'}")
        print(f"{'detections':<26}{'frames/s':>9}{'recorded':>10}{'ratio':>7}{'pipeline ms':>13}{'replay ms':>11}"
              f"{'overhead':>10}{'objects/frame':>15}{'CPU ms/frame':>14}{'busiest ms':>12}")
        for name, fps, rec, pipe_ms, rep_ms, objs, cpu_ms, crit_ms in rows:
            print(f"{name:<26}{fps:>9.2f}{rec:>10.1f}{fps / rec:>7.2f}{pipe_ms:>13.0f}{rep_ms:>11.0f}"
                  f"{rep_ms / pipe_ms:>10.2f}{objs:>15.1f}{cpu_ms:>14.0f}{crit_ms:>12.0f}")
        print(f"ratio = replay frames/s / recorded frames/s (>= 1: faster than real time); overhead = replay ms / "
              f"pipeline ms per frame (reading, converting, debug image, serializing, writing); load average now "
              f"{os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
