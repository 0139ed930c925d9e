"""Benchmark: the node's debug view per frame at 640x360, rgb8 `debug_image` vs JPEG
`debug_image/compressed` (render + encode + CDR serialization, as the node publishes them).

One real OBJ-CDNet result (the shipped model on a rendered street pair) is drawn; the
baseline is the rgb8 Image measured in the same run.

    .venv/bin/python bench/debug_image.py [--repeat 30] [--quality 80]
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def _median_ms(fn, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1000.0)
    return float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--quality", type=int, default=80)
    args = ap.parse_args()
    import torch
    from rclpy.serialization import serialize_message

    from objcd_ros.geometry.synthetic import intrinsics, pose, render, street_scene
    from objcd_ros.pipeline import load_model
    from objcd_ros.pipeline.debug import encode_debug, render_debug_bgr
    from objcd_ros.ros import convert

    torch.set_num_threads(1)
    W, H = 640, 360
    K = intrinsics(W, H, 70.0)
    scene = street_scene(np.random.default_rng(3))
    key = render(scene, K, np.eye(4), (W, H))
    live = render(scene, K, pose(yaw_deg=3.0, t=(0.5, 0.0, 0.3)), (W, H))
    model = load_model(warn=lambda m: None).model
    with torch.no_grad():
        r = model.infer(live, key, None)
    header = convert.header_msg(1, "cam")

    def raw():
        bgr = render_debug_bgr(r, live, key, "ESTIMATED")
        return serialize_message(convert.rgb_image_msg(bgr[:, :, ::-1], header))

    def jpeg():
        from sensor_msgs.msg import CompressedImage

        bgr = render_debug_bgr(r, live, key, "ESTIMATED")
        m = CompressedImage(header=header, format="jpeg")
        m.data = encode_debug(bgr, ".jpg", args.quality)
        return serialize_message(m)

    bgr = render_debug_bgr(r, live, key, "ESTIMATED")
    t_render = _median_ms(lambda: render_debug_bgr(r, live, key, "ESTIMATED"), args.repeat)
    t_encode = _median_ms(lambda: encode_debug(bgr, ".jpg", args.quality), args.repeat)
    t_raw, t_jpeg = _median_ms(raw, args.repeat), _median_ms(jpeg, args.repeat)
    n_raw, n_jpeg = len(raw()), len(jpeg())
    print(f"debug view {bgr.shape[1]}x{bgr.shape[0]} ({len(r.changes)} objects), median of {args.repeat}:")
    print(f"  render {t_render:.2f} ms, JPEG encode (quality {args.quality}) {t_encode:.2f} ms")
    print(f"  baseline rgb8 debug_image: {t_raw:.2f} ms per frame, {n_raw / 1e6:.3f} MB serialized")
    print(f"  debug_image/compressed:    {t_jpeg:.2f} ms per frame, {n_jpeg / 1e3:.1f} kB serialized")
    print(f"  ratio compressed/raw: time {t_jpeg / t_raw:.2f}x, size {n_jpeg / n_raw:.3f}x")


if __name__ == "__main__":
    main()
