"""Benchmark of ``objcd fleet`` (issue 20; not a timed test): serial vs N local Ray workers.

4 demo-sized drives (``objcd synth-bag`` defaults: 384x192, 20 live frames each, the same street a
day apart) over a map built from the survey with the shipped model (detection_source model). The
baseline, measured in the same run: the same fleet code with ``--workers 1`` (one in-process worker,
torch threads 1). Then ``--workers N`` on a local Ray (``ray.init(num_cpus=N)``; 1 torch thread per
worker). Both stores must end with the same export. Goal: speed-up >= 1.6x with 2 workers on this
2-core machine. Prints the per-frame cost, each worker's peak memory, the writer's time per drive,
and a PROJECTION (arithmetic, not a measurement) of drives per hour on a 16-core node.

    OMP_NUM_THREADS=1 .venv/bin/python bench/fleet.py [--drives 4] [--frames 20] [--workers 2]
"""
from __future__ import annotations

import argparse
import io
import shutil
import tempfile
import time
from pathlib import Path

from objcd_ros.data.synth_bag import BagConfig, write_demo_bags
from objcd_ros.fleet.commands import run_fleet
from objcd_ros.mapping import seams
from objcd_ros.mapping.build import build_map
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.export import write_jsonl


def _run(db: Path, drives: list, values: dict, workers: int) -> tuple:
    t0 = time.perf_counter()
    out = run_fleet(str(db), drives, values, MapConfig(), "", workers, None, progress=False, log=lambda s: None)
    return time.perf_counter() - t0, out


def _export(db: Path) -> str:
    buf = io.StringIO()
    write_jsonl(str(db), buf)
    return buf.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--drives", type=int, default=4)
    ap.add_argument("--frames", type=int, default=20, help="live frames per drive (synth-bag default 20)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cores", type=int, default=16, help="the node the projection is for")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="objcd-bench-fleet-"))
    try:
        street = tmp / "street"
        write_demo_bags(street, BagConfig(live_frames=a.frames, seed=11, drives=a.drives))
        drives = [str(street / f"drive_{k}") for k in range(1, a.drives + 1)]
        values = seams.load_params(None, {})
        built = tmp / "BUILT.db"
        t0 = time.perf_counter()
        build_map(str(street / "map"), str(built), values, MapConfig(), log=lambda s: None)
        print(f"map built in {time.perf_counter() - t0:.1f} s; {a.drives} drives x {a.frames} frames, 384x192")
        dbs = {w: tmp / f"MAP_{w}.db" for w in (1, a.workers)}
        res = {}
        for w, db in dbs.items():
            shutil.copy(built, db)
            res[w] = _run(db, drives, values, w)
            frames = sum(o.summary.processed for o in res[w][1] if o.summary)
            ms = [o.ms_per_frame for o in res[w][1] if o.summary]
            print(f"workers {w}: {res[w][0]:.1f} s wall for {frames} frames ({1000 * res[w][0] / frames:.0f} ms/frame"
                  f" wall); worker ms/frame {min(ms):.0f}..{max(ms):.0f}; statuses "
                  f"{[o.status for o in res[w][1]]}")
        same = _export(dbs[1]) == _export(dbs[a.workers])
        t1, tn = res[1][0], res[a.workers][0]
        print(f"speed-up {a.workers} workers vs serial: {t1 / tn:.2f}x (goal >= 1.6x with 2 workers); "
              f"stores equal: {same}")
        outs = [o for o in res[a.workers][1] if o.summary]
        busy: dict = {}
        for o in outs:
            busy.setdefault(o.worker, []).append(o.ms_per_frame * o.summary.processed / 1000.0)
        print("reading time per worker (drives: s): " + "; ".join(f"{w}: {len(v)} drives, {sum(v):.1f} s"
                                                                  for w, v in sorted(busy.items())))
        print(f"so of the {tn:.1f} s wall, {tn - max(sum(v) for v in busy.values()):.1f} s were Ray start, actor "
              f"start (model + survey keyframes per actor), waiting and the writer; the load average was "
              f"{__import__('os').getloadavg()[0]:.1f} on {__import__('os').cpu_count()} cores")
        rss = sorted({(o.worker, round(o.rss_mb)) for o in outs})
        print("peak memory per worker (RSS, MiB): " + ", ".join(f"{w} {m}" for w, m in rss))
        apply_s = sum(o.apply_s for o in outs) / max(1, len(outs))
        ms_frame = sum(o.ms_per_frame for o in outs) / max(1, len(outs))
        print(f"writer: {apply_s * 1000:.0f} ms per drive (map step + one transaction)")
        per_drive_s = ms_frame * a.frames / 1000.0
        node = a.cores * 3600.0 / per_drive_s
        writer_cap = 3600.0 / max(apply_s, 1e-9)
        print(f"PROJECTION (arithmetic from the figures above, not measured): a {a.cores}-core node with "
              f"{a.cores} workers at {ms_frame:.0f} ms/frame (this machine's per-worker cost, {a.frames}-frame "
              f"drives) reads {node:.0f} drives/hour; one writer applies up to {writer_cap:.0f} drives/hour, so the "
              f"node does ~{min(node, writer_cap):.0f} drives/hour (memory: {a.cores} x the worker RSS above)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
