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
    """``M vec(X)`` reshaped to (n, m), without building M (differentiable).

    X, Mp: (n, m); Me: (p, q); edges1 (p, 2), edges2 (q, 2): directed (start, end).
    """
    out = Mp * X
    if edges1.shape[0] == 0 or edges2.shape[0] == 0:
        return out
    n, m = X.shape
    Y = Me * X.index_select(1, edges2[:, 1]).index_select(0, edges1[:, 1])  # (p, q): Me * x_{t1, t2}
    Z = X.new_zeros((n, Y.shape[1])).index_add(0, edges1[:, 0], Y)  # (n, q)
    # scatter the q columns onto G2's nodes; row-wise index_add is torch's fast path
    return out + X.new_zeros((m, n)).index_add(0, edges2[:, 0], Z.t().contiguous()).t()


class _Workspace:
    """Preallocated buffers for gradient-free products: re-faulting a fresh (p, q)
    array every iteration costs more than the arithmetic on it."""

    def __init__(self, Mp: Tensor, Me: Tensor, edges1: Tensor, edges2: Tensor) -> None:
        n, m = Mp.shape
        self.Mp, self.Me = Mp, Me
        self.s1, self.t1, self.s2, self.t2 = edges1[:, 0], edges1[:, 1], edges2[:, 0], edges2[:, 1]
        self.has_edges = edges1.shape[0] > 0 and edges2.shape[0] > 0
        if self.has_edges:
            self.Y = Me.new_empty(Me.shape)
            self.Z = Me.new_empty((n, Me.shape[1]))
            self.E = Me.new_empty((m, n))

    def product(self, X: Tensor) -> Tensor:
        out = self.Mp * X
        if not self.has_edges:
            return out
        torch.index_select(X.index_select(1, self.t2), 0, self.t1, out=self.Y)
        self.Y.mul_(self.Me)
        self.Z.zero_().index_add_(0, self.s1, self.Y)
        self.E.zero_().index_add_(0, self.s2, self.Z.t().contiguous())
        return out.add_(self.E.t())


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
    if torch.is_grad_enabled() and (Mp.requires_grad or Me.requires_grad):
        product = lambda x: factorized_affinity_product(x, Mp, Me, edges1, edges2)  # noqa: E731
    else:
        product = _Workspace(Mp.detach(), Me.detach(), edges1, edges2).product
    for _ in range(int(iterations)):
        w = product(v)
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
