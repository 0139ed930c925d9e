"""Object graphs: nodes are boxes, edges by Delaunay triangulation of box centres or full.

Edges are returned *directed*, both directions of every undirected edge, as an
(E, 2) int64 array of (start, end) node indices: the layout the factorized affinity
(and pygmtools' ``connectivity``) expects for an undirected graph.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

GRAPH_KINDS = ("delaunay", "full")


def _chain(order: np.ndarray) -> set:
    return {(int(a), int(b)) for a, b in zip(order[:-1], order[1:])}


def _undirected_delaunay(points: np.ndarray) -> set:
    """Undirected Delaunay edges of distinct points; collinear points become a chain."""
    k = len(points)
    if k < 2:
        return set()
    if k == 2:
        return {(0, 1)}
    centred = points - points.mean(0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] <= 1e-9 * max(sv[0], 1e-12):  # collinear: the triangulation degenerates to a path
        return _chain(np.argsort(centred @ np.linalg.svd(centred)[2][0], kind="stable"))
    from scipy.spatial import Delaunay

    tri = Delaunay(points)
    edges = set()
    for a, b, c in tri.simplices:
        for u, v in ((a, b), (b, c), (a, c)):
            edges.add((int(min(u, v)), int(max(u, v))))
    return edges


def undirected_edges(centres: np.ndarray, kind: str = "delaunay") -> np.ndarray:
    """Undirected edges (i < j) of the object graph over ``centres`` (N, 2), shape (P, 2).

    ``kind="full"`` joins every pair. ``"delaunay"`` triangulates the distinct
    centres (scipy); fewer than 3 distinct centres or collinear ones give a path;
    a duplicated centre is joined to its first copy and inherits that copy's edges.
    """
    if kind not in GRAPH_KINDS:
        raise ValueError(f"graph kind must be one of {GRAPH_KINDS}, got {kind!r}")
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    n = len(centres)
    if n < 2:
        return np.zeros((0, 2), np.int64)
    if kind == "full":
        i, j = np.triu_indices(n, 1)
        return np.stack([i, j], 1).astype(np.int64)
    uniq, first, inverse = np.unique(centres, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    rep = first[inverse]  # representative (first copy) of every node
    base = _undirected_delaunay(uniq)
    members = [np.flatnonzero(inverse == u) for u in range(len(uniq))]
    edges = set()
    for a, b in base:  # every copy of a joins every copy of b
        for u in members[a]:
            for v in members[b]:
                edges.add((int(min(u, v)), int(max(u, v))))
    for i in range(n):
        if rep[i] != i:
            edges.add((int(rep[i]), i))
    if not edges:
        return np.zeros((0, 2), np.int64)
    return np.array(sorted(edges), dtype=np.int64)


def directed(edges: np.ndarray) -> np.ndarray:
    """Both directions of undirected edges (P, 2) -> (2P, 2): first all (i, j), then (j, i)."""
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    return np.concatenate([edges, edges[:, ::-1]], 0)


def build_graph(centres: np.ndarray, kind: str = "delaunay") -> Tuple[np.ndarray, np.ndarray]:
    """(undirected (P, 2), directed (2P, 2)) edges of the object graph."""
    und = undirected_edges(centres, kind)
    return und, directed(und)
