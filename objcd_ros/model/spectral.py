"""Spectral graph matching on the factorized affinity (Zhou & De la Torre, 2012).

The affinity of the paper, M (nm x nm), has node affinities Mp (n x m) on its
diagonal and edge affinities Me (p x q) at ``M[(i,a),(j,b)]`` for directed edges
``i->j`` in G1 and ``a->b`` in G2 (the layout of pygmtools' ``build_aff_mat``). It
is never materialised: ``M vec(X) = vec(Mp * X + G1 (Me * (X[t1][:, t2])) G2^T)``
with the start-node incidences G1, G2 applied as index additions. One product costs
O(nm + pm + pq) time and memory, so power iteration scales to hundreds of nodes.
Everything is torch and differentiable (gradients flow through the iterations).
"""
from __future__ import annotations

import torch
from torch import Tensor


def factorized_affinity_product(X: Tensor, Mp: Tensor, Me: Tensor, edges1: Tensor,
                                edges2: Tensor) -> Tensor:
    """``M vec(X)`` reshaped to (n, m), without building M.

    X, Mp: (n, m); Me: (p, q); edges1 (p, 2), edges2 (q, 2): directed (start, end).
    """
    out = Mp * X
    if edges1.shape[0] == 0 or edges2.shape[0] == 0:
        return out
    s1, t1 = edges1[:, 0], edges1[:, 1]
    s2, t2 = edges2[:, 0], edges2[:, 1]
    Y = Me * X.index_select(0, t1).index_select(1, t2)  # (p, q): Me[e1,e2] x_{t1, t2}
    Z = torch.zeros((X.shape[0], Y.shape[1]), dtype=X.dtype, device=X.device).index_add(0, s1, Y)
    return out + torch.zeros_like(X).index_add(1, s2, Z)


def dense_affinity(Mp: Tensor, Me: Tensor, edges1: Tensor, edges2: Tensor) -> Tensor:
    """The explicit (nm, nm) affinity, column-major ``vec`` (index ``a * n + i``), for tests."""
    n, m = Mp.shape
    K = torch.zeros((m, n, m, n), dtype=Mp.dtype, device=Mp.device)
    if edges1.shape[0] and edges2.shape[0]:
        s1 = edges1[:, 0].repeat_interleave(edges2.shape[0])
        t1 = edges1[:, 1].repeat_interleave(edges2.shape[0])
        s2 = edges2[:, 0].repeat(edges1.shape[0])
        t2 = edges2[:, 1].repeat(edges1.shape[0])
        K = K.index_put((s2, s1, t2, t1), Me.reshape(-1), accumulate=True)
    K = K.reshape(n * m, n * m)
    return K + torch.diag(Mp.t().reshape(-1))


def spectral_matching(Mp: Tensor, Me: Tensor, edges1: Tensor, edges2: Tensor,
                      iterations: int = 50, tol: float = 1e-6) -> Tensor:
    """Leading eigenvector of M by power iteration, as an (n, m) matrix of unit Frobenius norm.

    Starts from the uniform vector (as pygmtools' ``sm``); stops after ``iterations``
    products or when the update changes by less than ``tol``. M should be
    nonnegative (the callers rectify their affinities) so that the Perron vector is
    the one found. Empty graphs give an empty (n, m) result.
    """
    n, m = Mp.shape
    if n == 0 or m == 0:
        return Mp.new_zeros((n, m))
    v = Mp.new_full((n, m), 1.0 / float(n * m) ** 0.5)
    for _ in range(int(iterations)):
        w = factorized_affinity_product(v, Mp, Me, edges1, edges2)
        norm = torch.linalg.vector_norm(w)
        if float(norm.detach()) == 0.0:  # M == 0: keep the uniform vector
            break
        w = w / norm
        done = float(torch.linalg.vector_norm((w - v).detach())) < tol
        v = w
        if done:
            break
    return v


def dense_spectral_matching(K: Tensor, n: int, m: int, iterations: int = 50,
                            tol: float = 1e-6) -> Tensor:
    """Power iteration on an explicit (nm, nm) affinity; same start and stop as above."""
    v = K.new_full((n * m,), 1.0 / float(n * m) ** 0.5)
    for _ in range(int(iterations)):
        w = K @ v
        w = w / torch.linalg.vector_norm(w)
        done = float(torch.linalg.vector_norm(w - v)) < tol
        v = w
        if done:
            break
    return v.reshape(m, n).t()
