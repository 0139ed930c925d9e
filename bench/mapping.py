"""Benchmark of the object map (issue 15 targets; not a timed test).

1. The mapping step per live frame (``Observer.step``: R*Tree query, visibility, association with
   the EGMNet term, evidence, the change net on associated pairs, the tentative landmarks' ray check,
   the candidate tracker) with ``--landmarks`` (300) in the store, against the baselines measured in
   the same run: the change pipeline's own step on the same kind of frame (``ChangePipeline.process``,
   640x360, external boxes, the shipped model), and the same step with the per-ray check (one
   ``RayLandmark.evidence`` call per ray in view, as before ``rays.RaySet``) on the same frames, the
   two observers stepped in turns (wall and CPU time). Target: the mapping step adds <= 10 ms per frame.
2. The visible-landmark query from a pose with ``--big`` (100,000) landmarks in the store:
   ``query.visible_ids`` (R*Tree bounds, the bounds-only cull, positions of the rest, visibility),
   against, in the same run and on the same poses, the R*Tree query reading every position in the
   frustum's box (``positions_in_box`` + visibility, before the cull) and a full scan (every position
   read, the same visibility test). Target: <= 5 ms.

    OMP_NUM_THREADS=1 .venv/bin/python bench/mapping.py [--landmarks 300] [--big 100000] [--frames 60]
        [--tentative 0.4] [--against TREE] [--skip-query]

``--against TREE`` (e.g. a checkout of main) steps the same frames with that tree's ``objcd_ros`` in a child
process, in turns with this tree's observers, and checks that both end with the same evidence and tracks.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Tuple

import numpy as np

from objcd_ros.data.camera import camera_pose, intrinsics
from objcd_ros.mapping.build import write_survey
from objcd_ros.mapping.config import MapConfig
from objcd_ros.mapping.evidence import Landmark, Observation
from objcd_ros.mapping.geometry import project
from objcd_ros.mapping.observe import LiveFrame, Observer, visible_ids, visible_landmarks
from objcd_ros.mapping.evidence import Observation as _Obs
from objcd_ros.mapping.store import MapStore
from objcd_ros.mapping.tracks import View
from objcd_ros.mapping.update import LandmarkCache
from objcd_ros.mapping.visibility import frustum_aabb, visibility

W, H = 640, 360
K = intrinsics(W, H, 90.0)
CATS = ("traffic_sign", "trash_bin", "bollard", "car", "street_light", "bench")
EMB = 128


def street(n: int, rng: np.random.Generator, spacing: float = 0.5, tentative: float = 0.0):
    """n landmarks along a street (x), both sides, and survey keyframes every 3 m; a share ``tentative``
    of them seen by one keyframe only (no position: the observer checks them along their ray)."""
    length = n * spacing
    keys = [View(10**9 * k, K, camera_pose(3.0 * k, -1.5, 1.5), (H, W), k) for k in range(int(length / 3) + 2)]
    lms = []
    for i in range(n):
        X = np.array([rng.uniform(0, length), rng.choice([-1, 1]) * rng.uniform(3, 10), rng.uniform(0.3, 3)])
        e = rng.normal(size=EMB)
        lm = Landmark(CATS[i % len(CATS)], X, np.array([rng.uniform(0.3, 2), rng.uniform(0.5, 2)]), 0.1,
                      e / np.linalg.norm(e), views=3)
        k = min(len(keys) - 1, max(0, int((X[0] - 12) / 3)))  # a keyframe ~12 m before it
        p, z = project(X[None], K, keys[k].T)
        hw = 0.5 * lm.size_m[0] * K[0, 0] / max(z[0], 1)
        lm.observations = [Observation("map", keys[k].stamp_ns, (p[0, 0] - hw, p[0, 1] - hw, p[0, 0] + hw,
                                                                  p[0, 1] + hw), lm.category)]
        if rng.random() < tentative:
            lm.X, lm.sigma_m, lm.views = None, float("inf"), 1
        lms.append(lm)
    return keys, lms, length


def make_store(path: Path, n: int, seed: int = 0, tentative: float = 0.0):
    keys, lms, length = street(n, np.random.default_rng(seed), tentative=tentative)
    write_survey(str(path), "bench", f"bench-{n}", [(v, "cam") for v in keys], lms, {})
    return keys, length


def live_frames(store: MapStore, keys, length: float, frames: int, change_net, C: int, seed: int = 1):
    """Live frames along the street: detections at most visible landmarks' projections plus clutter."""
    import torch

    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)  # the RoI features: the same frames in every process (--against)
    cfg = MapConfig()
    cache = LandmarkCache(store)
    out = []
    for i in range(frames):
        x = (i + 0.5) / frames * max(length - 20, 1)
        v = View(10**9 * (10**6 + i), K, camera_pose(x, -1.5 + 0.5 * math.sin(i / 5), 1.5,
                                                     yaw=math.radians(8 * math.sin(i / 7))), (H, W), i)
        lms, vis = visible_landmarks(cache, v, cfg)
        boxes, cats, embs = [], [], []
        for lm, ok, b in zip(lms, vis.visible if vis is not None else [], vis.boxes if vis is not None else []):
            if ok and rng.random() < 0.8:
                boxes.append(b + rng.normal(0, 1.0, 4))
                cats.append(lm.category)
                embs.append(lm.emb)
        for _ in range(5):  # clutter / new objects
            x0, y0 = rng.uniform(0, W - 40), rng.uniform(0, H - 40)
            s = rng.uniform(10, 40)
            boxes.append(np.array([x0, y0, x0 + s, y0 + s]))
            cats.append(CATS[int(rng.integers(len(CATS)))])
            e = rng.normal(size=EMB)
            embs.append(e / np.linalg.norm(e))
        m = len(boxes)
        k = min(len(keys) - 1, max(0, int(x / 3)))
        kf_boxes = np.array([o.box for lm in lms for o in lm.observations if o.stamp_ns == keys[k].stamp_ns]
                            ).reshape(-1, 4)
        O_kf, O_live = torch.randn(max(1, len(kf_boxes)), C, 7, 7), torch.randn(max(1, m), C, 7, 7)
        # the shipped change head also compares the objects' pixels (roi_pixels: N x 3 x 16 x 16)
        P_kf, P_live = torch.rand(max(1, len(kf_boxes)), 3, 16, 16), torch.rand(max(1, m), 3, 16, 16)
        pix = getattr(change_net, "pixel_net", None) is not None
        # and, with a change combiner, the boxes (change_combiner: logistic)
        B_kf = torch.tensor([[0.0, 0.0, 12.0, 30.0]]).repeat(len(O_kf), 1)
        B_live = torch.tensor([[0.0, 0.0, 14.0, 28.0]]).repeat(len(O_live), 1)

        def dist(ki, li, O_kf=O_kf, O_live=O_live, P_kf=P_kf, P_live=P_live, B_kf=B_kf, B_live=B_live):
            i, j = torch.as_tensor(ki), torch.as_tensor(li)
            with torch.no_grad():
                extra = (P_kf[i], P_live[j], B_kf[i], B_live[j]) if pix else ()
                return change_net(O_kf[i], O_live[j], *extra).distance.numpy()

        out.append(LiveFrame(v, np.array(boxes).reshape(-1, 4), cats, np.ones(m), np.array(embs).reshape(m, EMB),
                             keys[k].stamp_ns, kf_boxes, rng.uniform(0, 1, (len(kf_boxes), m)), dist, 0.05))
    return out


class PerRayObserver(Observer):
    """The observer with the ray check as it was before ``rays.RaySet``: every ray in or near the view
    checked by its own ``RayLandmark.evidence`` call (the paired baseline of the step bench)."""

    def _ray_evidence(self, lms, live, owners):
        rays = self._ray_set(live.view).rays
        if not rays:
            return set()
        v, stamp = live.view, live.view.stamp_ns
        occ = (np.array([lm.X for lm in lms]).reshape(-1, 3), np.array([lm.size_m for lm in lms]).reshape(-1, 2))
        if len(getattr(self, "_ray_pts", ())) != sum(len(r.points) for r in rays):
            self._ray_pts = np.concatenate([r.points for r in rays])
            self._ray_of = np.concatenate([np.full(len(r.points), k) for k, r in enumerate(rays)])
        uv, z = project(self._ray_pts, v.K, v.T)
        h, w = v.size
        near = (z > self.cfg.near_m) & (np.abs(uv[:, 0] - 0.5 * w) < w) & (np.abs(uv[:, 1] - 0.5 * h) < h)
        explained = set()
        for k in np.unique(self._ray_of[near]):
            ray = rays[int(k)]
            kind, j = ray.evidence(live.boxes, live.categories, v.K, v.T, v.size, occ, self.cfg, owners)
            if kind == "same":
                explained.add(j)
                self._count(ray.lm.id, "same", stamp, _Obs("drive", stamp, tuple(float(x) for x in live.boxes[j]),
                                                            live.categories[j], float(live.scores[j]), "same"))
            elif kind == "missed":
                self._count(ray.lm.id, "missed", stamp)
        return explained


def _digest(obs: Observer) -> str:
    """The drive's evidence and candidate tracks of an observer, as text (the same in two trees = the same
    decisions)."""
    ev = {int(k): v.as_dict() for k, v in sorted(obs.evidence.items())}
    tracks = [[int(v.stamp_ns) for v in t.views] for t in obs.tracker.tracks]
    return json.dumps([ev, tracks], sort_keys=True)


def serve_steps(n: int, frames: int, tentative: float) -> None:
    """The other tree's side of ``--against``: build the same store and frames, then step frame i on each
    request line "i" and answer "wall_ms cpu_ms"; "digest" answers the evidence (``_digest``)."""
    import torch

    from objcd_ros.pipeline import load_model

    torch.set_num_threads(1)
    model = load_model(warn=lambda s: None).model
    with tempfile.TemporaryDirectory() as d:
        db = Path(d) / "MAP.db"
        keys, length = make_store(db, n, tentative=tentative)
        store = MapStore(str(db))
        lives = live_frames(store, keys, length, frames, model.change_net, model.detector.out_channels)
        obs = Observer(MapConfig(), LandmarkCache(store))
        print("ready", flush=True)
        for line in sys.stdin:
            if line.strip() == "digest":
                print(_digest(obs), flush=True)
                break
            c0 = time.process_time()
            st = obs.step(lives[int(line)])
            print(f"{st.ms} {(time.process_time() - c0) * 1000}", flush=True)
        store.close()


class Against:
    """The same step in another source tree (``--against TREE``, e.g. main's), in a child process stepped in
    turns with this one's frames."""

    def __init__(self, tree: str, n: int, frames: int, tentative: float) -> None:
        env = dict(os.environ, PYTHONPATH=tree)
        self.proc = subprocess.Popen([sys.executable, __file__, "--serve-step", "--landmarks", str(n), "--frames",
                                      str(frames), "--tentative", str(tentative)], env=env, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        if self.proc.stdout.readline().strip() != "ready":
            raise SystemExit(f"--against {tree}: the child did not start")

    def step(self, i: int) -> Tuple[float, float]:
        self.proc.stdin.write(f"{i}\n")
        self.proc.stdin.flush()
        wall, cpu = self.proc.stdout.readline().split()
        return float(wall), float(cpu)

    def digest(self) -> str:
        self.proc.stdin.write("digest\n")
        self.proc.stdin.flush()
        out = self.proc.stdout.readline().strip()
        self.proc.wait()
        return out


def pipeline_baseline(model, repeat: int) -> float:
    """ms of ChangePipeline.process on a 640x360 frame with 20 external boxes (the step the map adds to)."""
    from objcd_ros.pipeline import ChangePipeline, ExternalDetections, Frame, PipelineConfig

    rng = np.random.default_rng(2)
    pipe = ChangePipeline(model, PipelineConfig(detection_source="external"))
    boxes = np.array([[x, 150, x + 30, 200] for x in range(10, 610, 30)], np.float32)
    dets = ExternalDetections(boxes, ["traffic_sign"] * len(boxes), np.ones(len(boxes)))
    img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    pipe.add_keyframe(Frame(1, "map", img, K, camera_pose(0, -1.5, 1.5), dets))
    ms = []
    for i in range(repeat + 1):
        t = time.perf_counter()
        res = pipe.process(Frame(10 + i, "cam", img, K, camera_pose(1.0, -1.2, 1.5), dets))
        assert res.ok, res
        ms.append((time.perf_counter() - t) * 1000)
    pipe.close()
    return float(np.median(ms[1:]))


def step_bench(n: int, frames: int, model, tentative: float = 0.0, against: str = "") -> None:
    C = model.detector.out_channels
    other = Against(against, n, frames, tentative) if against else None
    with tempfile.TemporaryDirectory() as d:
        db = Path(d) / "MAP.db"
        keys, length = make_store(db, n, tentative=tentative)
        store = MapStore(str(db))
        lives = live_frames(store, keys, length, frames, model.change_net, C)
        obs = Observer(MapConfig(), LandmarkCache(store))
        ref = PerRayObserver(MapConfig(), LandmarkCache(store))
        for o in (obs, ref):
            o.step(lives[0])  # imports, caches
        if other is not None:
            other.step(0)
        ms, cpu, ref_ms, ref_cpu, vis, cn, oth_ms, oth_cpu = [], [], [], [], [], [], [], []
        for i, lf in enumerate(lives[1:]):
            turns = [(obs, ms, cpu), (ref, ref_ms, ref_cpu)] + ([(other, oth_ms, oth_cpu)] if other else [])
            for o, wall, proc in turns[i % len(turns):] + turns[:i % len(turns)]:  # each goes first in turn
                if o is other:
                    w, c = other.step(i + 1)
                    wall.append(w)
                    proc.append(c)
                    continue
                c0 = time.process_time()
                st = o.step(lf)
                proc.append((time.process_time() - c0) * 1000)
                wall.append(st.ms)
                if o is obs:
                    vis.append(st.visible)
                    cn.append(st.change_net_ms)
        assert obs.evidence == ref.evidence, "the vectorised and the per-ray ray check disagree"
        same = other is None or other.digest() == _digest(obs)
        n_tent = len(store.tentative_ids())
        n_rays = len(obs.rays or [])
        store.close()
    base = pipeline_baseline(model, 5)
    med, ref_med = float(np.median(ms)), float(np.median(ref_ms))
    print(f"mapping step, {n} landmarks ({tentative:.0%} tentative: {n_tent}, of which {n_rays} read as rays along "
          f"this drive), {frames - 1} frames ({np.mean(vis):.0f} visible landmarks and "
          f"{np.mean([len(f.boxes) for f in lives]):.0f} detections per frame): median {med:.2f} ms "
          f"(CPU {np.median(cpu):.2f} ms), p90 {np.percentile(ms, 90):.2f} ms; of which the change net on every "
          f"associated pair (none matched by the pipeline here: the worst case) {np.median(cn):.2f} ms")
    print(f"  baseline, same frames in turns, per-ray check: median {ref_med:.2f} ms (CPU {np.median(ref_cpu):.2f} ms);"
          f" ratio vectorised / per-ray {med / ref_med:.3f} (CPU {np.median(cpu) / np.median(ref_cpu):.3f}); "
          f"the same evidence")
    if other is not None:
        om = float(np.median(oth_ms))
        print(f"  baseline, same frames in turns, the tree {against}: median {om:.2f} ms (CPU "
              f"{np.median(oth_cpu):.2f} ms); ratio this tree / that {med / om:.3f} (CPU "
              f"{np.median(cpu) / np.median(oth_cpu):.3f}); {'the same' if same else 'DIFFERENT'} evidence and tracks")
    print(f"  baseline ChangePipeline.process (640x360, 20 external boxes): {base:.1f} ms/frame")
    print(f"  ratio mapping / pipeline: {med / base:.3f}  (target: <= 10 ms absolute; "
          f"{'met' if med <= 10 else 'NOT met'} on this machine now)")


def query_bench(n: int, repeat: int) -> None:
    cfg = MapConfig()
    with tempfile.TemporaryDirectory() as d:
        db = Path(d) / "MAP.db"
        t0 = time.perf_counter()
        keys, length = make_store(db, n)
        build_s = time.perf_counter() - t0
        store = MapStore(str(db))
        rng = np.random.default_rng(3)
        poses = [camera_pose(rng.uniform(0, length - 100), -1.5, 1.5, yaw=math.radians(rng.uniform(-20, 20)))
                 for _ in range(repeat)]
        rt, old, scan, counts = [], [], [], []
        for k, T in enumerate(poses):
            v = View(0, K, T, (H, W))
            for name in ("new", "old")[::1 if k % 2 else -1]:  # in turns: neither always meets a cold cache
                t = time.perf_counter()
                if name == "new":
                    ids, _vis = visible_ids(store, v, cfg)
                    rt.append((time.perf_counter() - t) * 1000)
                else:
                    lo, hi = frustum_aabb(K, T, (H, W), cfg.far_m)
                    oid, X, S = store.positions_in_box(lo, hi)
                    old_ids = oid[visibility(X, S, K, T, (H, W), cfg).visible] if len(oid) else oid
                    old.append((time.perf_counter() - t) * 1000)
            got = {int(i) for i in ids}
            counts.append(len(ids))
            t = time.perf_counter()  # baseline: every position from the store, the same visibility test
            rows = np.array(store.con.execute("SELECT id, assoc_x, assoc_y, assoc_z, width_m, height_m FROM landmarks "
                                              "WHERE x IS NOT NULL").fetchall())
            full = visibility(rows[:, 1:4], rows[:, 4:6], K, T, (H, W), cfg)
            scan.append((time.perf_counter() - t) * 1000)
            want = {int(i) for i in rows[full.visible, 0]}
            assert want == got == {int(i) for i in old_ids}, "the R*Tree query and the full scan disagree"
        store.close()
    a, o, b = float(np.median(rt)), float(np.median(old)), float(np.median(scan))
    print(f"visible-landmark query, {n} landmarks (store written in {build_s:.1f} s), {repeat} poses, "
          f"{np.mean(counts):.0f} visible on average: R*Tree {a:.2f} ms (p90 {np.percentile(rt, 90):.2f})")
    print(f"  baseline R*Tree reading every position in the frustum's box (no cull), same poses in turns: "
          f"{o:.2f} ms (p90 {np.percentile(old, 90):.2f}); ratio {a / o:.3f}")
    print(f"  baseline full scan + the same visibility test: {b:.1f} ms")
    print(f"  ratio R*Tree / scan: {a / b:.4f}  (target: <= 5 ms absolute; {'met' if a <= 5 else 'NOT met'} "
          f"on this machine now)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--landmarks", type=int, default=300)
    ap.add_argument("--big", type=int, default=100_000)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--poses", type=int, default=30)
    ap.add_argument("--tentative", type=float, default=0.4,
                    help="share of the step bench's landmarks left tentative (the streets of issue 15: 55 of 124)")
    ap.add_argument("--skip-step", action="store_true", help="only the query bench")
    ap.add_argument("--skip-query", action="store_true", help="only the step bench")
    ap.add_argument("--against", default="", metavar="TREE",
                    help="also step the same frames in turns with the objcd_ros of another source tree (e.g. main's)")
    ap.add_argument("--serve-step", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve_step:
        return serve_steps(args.landmarks, args.frames, args.tentative)

    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    import torch

    from objcd_ros.pipeline import load_model

    torch.set_num_threads(1)
    model = load_model(warn=lambda s: None).model
    if not args.skip_step:
        step_bench(args.landmarks, args.frames, model, args.tentative, args.against)
    if not args.skip_query:
        query_bench(args.big, args.poses)
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
