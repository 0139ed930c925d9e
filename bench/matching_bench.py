"""Benchmark: factorized spectral matching (ours) vs pygmtools dense build_aff_mat + sm.

Random Delaunay object graphs with n = m nodes; random nonnegative node and edge
affinities. Every case runs in a fresh subprocess so that its peak memory (max RSS
above the process's baseline) is its own. Both solvers use the same start vector,
stopping rule (tol 1e-5) and iteration cap (50), float32.

    PYTHONPATH=. python bench/matching_bench.py [--threads 2] [--sizes 10 50 100] [--large 500]
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np


def _problem(n: int, seed: int = 0):
    from objcd_ros.model.graphs import build_graph

    rng = np.random.default_rng(seed)
    e1 = build_graph(rng.random((n, 2)))[1]
    e2 = build_graph(rng.random((n, 2)))[1]
    Mp = rng.random((n, n), dtype=np.float32)
    Me = rng.random((len(e1), len(e2)), dtype=np.float32)
    return Mp, Me, e1, e2


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _case(solver: str, n: int, threads: int, repeats: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    Mp, Me, e1, e2 = _problem(n)
    if solver == "ours":
        from objcd_ros.model.spectral import spectral_matching

        args = (torch.from_numpy(Mp), torch.from_numpy(Me), torch.from_numpy(e1), torch.from_numpy(e2))
        run = lambda: spectral_matching(*args, iterations=50, tol=1e-5).numpy()
    else:
        import pygmtools as pygm

        pygm.set_backend("numpy")
        na, ea = Mp[None], Me[None]

        def run():
            K = _build(pygm, na, ea, e1, e2, n)
            x = pygm.sm(K, np.array([n]), np.array([n]), max_iter=50)[0]
            return x / np.linalg.norm(x)
    base = _rss_mb()
    with torch.no_grad():
        t0 = time.perf_counter()
        out = run()
        first = time.perf_counter() - t0
        times = [first]
        for _ in range(repeats - 1):
            t0 = time.perf_counter()
            out = run()
            times.append(time.perf_counter() - t0)
    return {"solver": solver, "n": n, "time_s": float(np.median(times)), "peak_mb": _rss_mb() - base,
            "result": out.astype(np.float64).round(8).tolist() if n <= 50 else None}


def _build(pygm, na, ea, e1, e2, n):
    """pygmtools' dense affinity from precomputed node and edge affinities."""
    z = np.float32
    return pygm.utils.build_aff_mat(np.zeros((1, n, 1), z), np.zeros((1, len(e1), 1), z), e1[None],
                                    np.zeros((1, n, 1), z), np.zeros((1, len(e2), 1), z), e2[None],
                                    node_aff_fn=lambda a, b: na, edge_aff_fn=lambda a, b: ea)


def _spawn(solver: str, n: int, threads: int, repeats: int) -> dict:
    cmd = [sys.executable, __file__, "--case", solver, str(n), "--threads", str(threads), "--repeats", str(repeats)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2,
                    help="torch threads (on a loaded 2-core machine 1 can be faster)")
    ap.add_argument("--sizes", type=int, nargs="*", default=[10, 50, 100])
    ap.add_argument("--large", type=int, nargs="*", default=[500])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--case", nargs=2, metavar=("SOLVER", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(_case(args.case[0], int(args.case[1]), args.threads, args.repeats)))
        return 0
    print(f"threads={args.threads}; Delaunay graphs n = m; median of {args.repeats} runs; "
          f"peak = max RSS increase in a fresh process")
    print(f"{'n=m':>5} {'edges':>6} {'ours ms':>9} {'pygm ms':>9} {'speedup':>8} {'ours MB':>8} {'pygm MB':>8} "
          f"{'mem ratio':>9} {'max|diff|':>9}")
    for n in args.sizes:
        ours = _spawn("ours", n, args.threads, args.repeats)
        ref = _spawn("pygm", n, args.threads, max(1, args.repeats if n <= 50 else 2))
        diff = (float(np.max(np.abs(np.array(ours["result"]) - np.array(ref["result"]))))
                if ours["result"] is not None else float("nan"))
        p = len(_problem(n)[2])
        print(f"{n:>5} {p:>6} {ours['time_s'] * 1e3:>9.2f} {ref['time_s'] * 1e3:>9.2f} "
              f"{ref['time_s'] / ours['time_s']:>7.1f}x {ours['peak_mb']:>8.1f} {ref['peak_mb']:>8.1f} "
              f"{ref['peak_mb'] / max(ours['peak_mb'], 0.1):>8.1f}x {diff:>9.2e}")
    for n in args.large:
        ours = _spawn("ours", n, args.threads, args.repeats)
        p = len(_problem(n)[2])
        print(f"{n:>5} {p:>6} {ours['time_s'] * 1e3:>9.2f} {'-':>9} {'-':>8} {ours['peak_mb']:>8.1f}   (ours only)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
