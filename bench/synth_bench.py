"""Synthetic OBJCD generation speed: pairs per second at 512x256 on one core.

Prints wall-clock and CPU-time rates (the machine may be shared; CPU time is
what one core spends) for the in-memory generator and for generation plus
writing the dataset files, with the default (v2) settings, and the ratio to a
baseline measured in the same run: the v1-like generator (no catalogue reuse,
no clutter). Run:
    PYTHONPATH=. python bench/synth_bench.py [--pairs 64] [--size 512x256] [--sets 1,2,3,4]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time


def main() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)
    from objcd_ros.data.camera import parse_sets, parse_size
    from objcd_ros.data.dataset import DatasetWriter
    from objcd_ros.data.generator import SynthConfig, generate_pairs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=64)
    ap.add_argument("--size", default="512x256")
    ap.add_argument("--sets", default="1,2,3,4")
    ap.add_argument("--seed", type=int, default=123)
    a = ap.parse_args()
    w, h = parse_size(a.size)
    cfg = SynthConfig(width=w, height=h)
    base = SynthConfig(width=w, height=h, reuse=0.0, clutter=False)
    sets = parse_sets(a.sets)
    list(generate_pairs(a.seed + 1, len(sets), sets, cfg))  # warm-up (texture bank, templates)

    rates = {}
    for name, c_ in (("v1-like baseline", base), ("default", cfg)):
        t, c = time.perf_counter(), time.process_time()
        n = sum(1 for _ in generate_pairs(a.seed, a.pairs, sets, c_))
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        rates[name] = n / cpu
        print(f"generate  {w}x{h} sets {a.sets} {name:16s}: {n} pairs, {n / wall:6.1f} pairs/s wall, "
              f"{n / cpu:6.1f} pairs/s CPU")
    print(f"default / baseline (CPU rate): {rates['default'] / rates['v1-like baseline']:.2f}")

    with tempfile.TemporaryDirectory() as tmp:
        t, c = time.perf_counter(), time.process_time()
        with DatasetWriter(tmp) as wr:
            for s in generate_pairs(a.seed, a.pairs, sets, cfg):
                wr.write(s)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
    print(f"gen+write {w}x{h} sets {a.sets}: {n} pairs, {n / wall:6.1f} pairs/s wall, {n / cpu:6.1f} pairs/s CPU")
    print(f"load average: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
