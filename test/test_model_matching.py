"""Graphs, affinities, the factorized spectral solver, inference matching and losses."""
import numpy as np
import pytest
import torch

from objcd_ros.geometry import fundamental_from_poses
from objcd_ros.model.affinity import EdgeAffinity, node_affinity
from objcd_ros.model.attention import ObjectAttention
from objcd_ros.model.change_net import ChangeNet
from objcd_ros.model.graphs import build_graph, undirected_edges
from objcd_ros.model.losses import contrastive_loss, dustbin_matching_loss, graph_matching_loss
from objcd_ros.model.matching import GraphMatcher, ObjectGraph, mutual_matches
from objcd_ros.model.sinkhorn import log_sinkhorn_dustbin
from objcd_ros.model.spectral import (dense_affinity, dense_spectral_matching,
                                      factorized_affinity_product, spectral_matching)


def _random_problem(n, m, seed=0, kind="delaunay"):
    g = torch.Generator().manual_seed(seed)
    c1, c2 = np.random.default_rng(seed).random((n, 2)), np.random.default_rng(seed + 1).random((m, 2))
    e1 = torch.as_tensor(build_graph(c1, kind)[1])
    e2 = torch.as_tensor(build_graph(c2, kind)[1])
    Mp = torch.rand(n, m, generator=g, dtype=torch.float64)
    p, q = len(e1) // 2, len(e2) // 2  # directed = [forward; reversed]
    same, cross = (torch.rand(p, q, generator=g, dtype=torch.float64) for _ in range(2))
    Me = torch.cat([torch.cat([same, cross], 1), torch.cat([cross, same], 1)], 0)  # Me(e1,e2) = Me(-e1,-e2)
    return Mp, Me, e1, e2


# ---------------------------------------------------------------- graphs
def test_delaunay_square_and_full():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1.1]])
    und = undirected_edges(sq, "delaunay")
    assert len(und) == 5  # 4 sides + one diagonal
    assert len(undirected_edges(sq, "full")) == 6
    _, d = build_graph(sq)
    assert d.shape == (10, 2) and set(map(tuple, d[:5])) == set(map(tuple, d[5:, ::-1]))


def test_graph_degenerate_cases():
    assert undirected_edges(np.zeros((0, 2))).shape == (0, 2)
    assert undirected_edges(np.array([[1.0, 2.0]])).shape == (0, 2)
    assert undirected_edges(np.array([[0.0, 0], [5, 5]])).tolist() == [[0, 1]]
    line = np.array([[0.0, 0], [3, 3], [1, 1], [2, 2]])
    assert sorted(map(tuple, undirected_edges(line))) == [(0, 2), (1, 3), (2, 3)]
    dup = np.array([[0.0, 0], [1, 0], [0, 1], [1, 0]])  # node 3 duplicates node 1
    e = set(map(tuple, undirected_edges(dup)))
    assert (1, 3) in e and (0, 3) in e and (2, 3) in e and (0, 1) in e
    same = np.ones((3, 2))
    assert sorted(map(tuple, undirected_edges(same))) == [(0, 1), (0, 2)]


# ---------------------------------------------------------------- solver
@pytest.mark.parametrize("n,m,kind", [(5, 6, "delaunay"), (7, 4, "full"), (1, 3, "delaunay"), (3, 3, "full")])
def test_factorized_product_equals_dense(n, m, kind):
    Mp, Me, e1, e2 = _random_problem(n, m, n * 10 + m, kind)
    K = dense_affinity(Mp, Me, e1, e2)
    assert torch.allclose(K, K.t())  # both directions of each edge -> symmetric
    X = torch.rand(n, m, dtype=torch.float64)
    dense = (K @ X.t().reshape(-1)).reshape(m, n).t()
    assert torch.allclose(factorized_affinity_product(X, Mp, Me, e1, e2), dense)
    v = spectral_matching(Mp, Me, e1, e2, iterations=500, tol=1e-12)
    vd = dense_spectral_matching(K, n, m, iterations=500, tol=1e-12)
    assert torch.allclose(v, vd, atol=1e-9)
    evals, evecs = torch.linalg.eigh(K)
    lead = evecs[:, -1].reshape(m, n).t()
    lead = lead * torch.sign(lead.sum())
    assert torch.allclose(v, lead, atol=1e-6)


@pytest.mark.parametrize("n,m", [(4, 5), (8, 8), (10, 7)])
def test_matches_pygmtools_reference(n, m):
    pygm = pytest.importorskip("pygmtools")
    pygm.set_backend("numpy")
    Mp, Me, e1, e2 = _random_problem(n, m, 3 * n + m)
    node_aff = Mp.numpy()[None]
    edge_aff = Me.numpy()[None]
    K = pygm.utils.build_aff_mat(
        np.zeros((1, n, 1)), np.zeros((1, len(e1), 1)), e1.numpy()[None],
        np.zeros((1, m, 1)), np.zeros((1, len(e2), 1)), e2.numpy()[None],
        node_aff_fn=lambda a, b: node_aff, edge_aff_fn=lambda a, b: edge_aff)
    assert np.allclose(K[0], dense_affinity(Mp, Me, e1, e2).numpy())
    ref = pygm.sm(K, np.array([n]), np.array([m]), max_iter=1000)[0]
    ours = spectral_matching(Mp, Me, e1, e2, iterations=1000, tol=1e-10).numpy()
    ref = ref / np.linalg.norm(ref)
    assert np.allclose(ours, ref, atol=1e-4)


def test_permuting_one_graph_permutes_S():
    torch.manual_seed(0)
    n, m, C = 6, 7, 8
    c1, c2 = np.random.default_rng(1).random((n, 2)) * 100, np.random.default_rng(2).random((m, 2)) * 100
    perm = torch.randperm(m)

    def graph(centres, feat, hfeat_fn):
        boxes = torch.as_tensor(np.concatenate([centres - 5, centres + 5], 1))
        und, d = build_graph(centres)
        d = torch.as_tensor(d)
        return ObjectGraph(boxes.float(), feat, d, hfeat_fn(d))

    f1, f2 = torch.rand(n, C), torch.rand(m, C)
    h1 = lambda d: torch.stack([torch.sin(d[:, 0] + d[:, 1] + k) ** 2 for k in range(C)], 1).float()
    pair_feat = torch.rand(m, m, C)
    pair_feat = pair_feat + pair_feat.transpose(0, 1)
    g1 = graph(c1, f1, h1)
    g2 = graph(c2, f2, lambda d: pair_feat[d[:, 0], d[:, 1]])
    inv = torch.argsort(perm)
    g2p = graph(c2[perm.numpy()], f2[perm], lambda d: pair_feat[perm[d[:, 0]], perm[d[:, 1]]])
    F = torch.as_tensor(fundamental_from_poses(np.diag([100.0, 100, 1]), np.diag([100.0, 100, 1]),
                                               _pose(0.1, [1.0, 0, 0])))
    matcher = GraphMatcher(C, method="egmnet_dt", power_iterations=200).double()
    for g in (g1, g2, g2p):
        g.node_feat, g.edge_feat, g.boxes = g.node_feat.double(), g.edge_feat.double(), g.boxes.double()
    S = matcher(g1, g2, F).S
    Sp = matcher(g1, g2p, F).S
    assert torch.allclose(Sp, S[:, perm], atol=1e-8)
    assert torch.allclose(Sp[:, inv], S, atol=1e-8)


def _pose(yaw, t):
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = t
    return T


def test_epipolar_term_resolves_appearance_ambiguity():
    """Two identical-looking objects at the same image row: only the epipolar term tells them apart."""
    K = np.array([[500.0, 0, 320], [0, 500, 180], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.0, -1.0, 0.0]  # camera moves vertically: epipolar lines are vertical
    F = torch.as_tensor(fundamental_from_poses(K, K, T))
    # keyframe: A at x=200 and B at x=400; live: same objects shifted along y
    kb = torch.tensor([[180.0, 150, 220, 190], [380, 150, 420, 190]], dtype=torch.float64)
    lb = torch.tensor([[380.0, 60, 420, 100], [180, 60, 220, 100]], dtype=torch.float64)  # live 0 = B, live 1 = A
    feat = torch.ones(2, 4, dtype=torch.float64)
    e = torch.tensor([[0, 1], [1, 0]])
    H = torch.ones(2, 4, dtype=torch.float64)
    g1, g2 = ObjectGraph(kb, feat, e, H), ObjectGraph(lb, feat.clone(), e, H.clone())
    for method in ("egmnet_dt", "enn"):
        S = GraphMatcher(4, method=method).double()(g1, g2, F).S
        pairs, conf = mutual_matches(S, 0.5)
        assert pairs.tolist() == [[0, 1], [1, 0]], method
    S_app = GraphMatcher(4, method="gmn").double()(g1, g2, F).S
    assert torch.allclose(S_app, torch.ones_like(S_app))  # appearance alone: a tie


def test_mutual_matches_rules():
    S = torch.tensor([[0.9, 0.2, 0.1], [0.8, 0.3, 0.0], [0.1, 0.4, 0.45]])
    pairs, conf = mutual_matches(S, 0.5)
    assert pairs.tolist() == [[0, 0]] and conf.tolist() == pytest.approx([0.9])
    pairs, _ = mutual_matches(S, 0.3)
    assert pairs.tolist() == [[0, 0], [2, 2]]
    assert mutual_matches(torch.zeros(0, 3))[0].shape == (0, 2)
    assert mutual_matches(torch.zeros(2, 0))[0].shape == (0, 2)


def test_empty_graphs_give_empty_S():
    m = GraphMatcher(4)
    e0 = torch.zeros((0, 2), dtype=torch.long)
    g0 = ObjectGraph(torch.zeros(0, 4), torch.zeros(0, 6), e0, torch.zeros(0, 4))
    g3 = ObjectGraph(torch.tensor([[0.0, 0, 10, 10], [20, 0, 30, 10], [0, 20, 10, 30]]), torch.rand(3, 6),
                     torch.as_tensor(build_graph(np.array([[5.0, 5], [25, 5], [5, 25]]))[1]), torch.rand(6, 4))
    assert m(g0, g3, torch.eye(3)).S.shape == (0, 3)
    assert m(g3, g0, torch.eye(3)).S.shape == (3, 0)
    dustbin = GraphMatcher(4, normalization="sinkhorn_dustbin")
    for a, b, shape in ((g0, g3, (1, 4)), (g3, g0, (4, 1))):
        out = dustbin(a, b, torch.eye(3))
        assert out.log_assignment.shape == shape and torch.all(out.log_assignment == 0)
        assert out.S.numel() == 0
        loss = dustbin_matching_loss(out.log_assignment, torch.zeros(0, 2, dtype=torch.long))
        assert torch.isfinite(loss)


# ---------------------------------------------------------------- parts and losses
def test_attention_and_change_net_shapes_and_gradients():
    torch.manual_seed(0)
    att, cn = ObjectAttention(8), ChangeNet(8, hidden=4)
    O1, O2 = torch.rand(3, 8, 7, 7), torch.rand(3, 8, 7, 7)
    alpha, feat = att(O1)
    assert alpha.shape == (3, 7, 7) and feat.shape == (3, 8)
    assert torch.allclose(alpha.sum((1, 2)), torch.ones(3))
    out = cn(O1, O2)
    assert out.beta1.shape == (3, 7, 7) and out.distance.shape == (3,)
    assert torch.allclose(out.distance, ((out.c1 - out.c2) ** 2).sum(1))
    (feat.sum() + contrastive_loss(out.distance, torch.tensor([1, 0, 1]))).backward()
    for mod in (att, cn):
        for name, p in mod.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert att(torch.zeros(0, 8, 7, 7))[0].shape == (0, 7, 7)
    assert cn(torch.zeros(0, 8, 7, 7), torch.zeros(0, 8, 7, 7)).distance.shape == (0,)


def test_spectral_solver_is_differentiable_to_lambda():
    torch.manual_seed(0)
    ea = EdgeAffinity(4)
    X1, X2 = torch.rand(4, 6, requires_grad=True), torch.rand(5, 6)
    e1 = torch.as_tensor(build_graph(np.random.default_rng(0).random((4, 2)))[1])
    e2 = torch.as_tensor(build_graph(np.random.default_rng(1).random((5, 2)))[1])
    H1, H2 = torch.rand(len(e1), 4), torch.rand(len(e2), 4)
    v = spectral_matching(node_affinity(X1, X2), ea(H1, H2), e1, e2, iterations=20)
    loss = graph_matching_loss(v / v.max(), torch.tensor([[0, 1], [2, 3]]))
    loss.backward()
    assert ea.A.grad.abs().sum() > 0 and ea.B.grad.abs().sum() > 0 and X1.grad.abs().sum() > 0


def test_losses_values():
    S = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.3, 0.3]])
    small = graph_matching_loss(S, torch.tensor([[0, 0], [1, 1]]), tau=50.0)
    large = graph_matching_loss(S, torch.tensor([[0, 1], [1, 0]]), tau=50.0)
    assert small < 1e-6 < 10.0 < large
    assert graph_matching_loss(S, torch.zeros(0, 2)).item() == 0.0
    with pytest.raises(ValueError):
        graph_matching_loss(S, torch.tensor([[5, 0]]))
    d = torch.tensor([0.02, 0.02, 0.5])
    # unchanged pair: d; changed pair below the margin: 0.1 - d; changed pair far apart: 0
    assert contrastive_loss(d, torch.tensor([1, 0, 0])).item() == pytest.approx((0.02 + 0.08 + 0) / 3)


def test_sinkhorn_dustbin_partial_assignment():
    scores = torch.tensor([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    logP = log_sinkhorn_dustbin(scores, torch.tensor(5.0), iterations=100)
    P = logP.exp()
    assert P.shape == (3, 4)
    assert torch.allclose(P[:2].sum(1), torch.ones(2), atol=1e-3)
    assert torch.allclose(P[:, :3].sum(0), torch.ones(3), atol=1e-3)
    assert P[0, 0] > 0.85 and P[1, 1] > 0.85 and P[2, 2] > 0.85  # live 2 goes to the dustbin
    good = dustbin_matching_loss(logP, torch.tensor([[0, 0], [1, 1]]))
    bad = dustbin_matching_loss(logP, torch.tensor([[0, 2]]))
    assert good < bad


def test_workspace_and_autograd_paths_agree():
    Mp, Me, e1, e2 = _random_problem(9, 11, 5)
    fast = spectral_matching(Mp, Me, e1, e2, iterations=30, tol=0.0)
    Me_g = Me.clone().requires_grad_(True)
    slow = spectral_matching(Mp, Me_g, e1, e2, iterations=30, tol=0.0)
    assert slow.requires_grad and torch.allclose(fast, slow.detach(), atol=1e-12)


def test_feature_norm_l2_makes_affinity_scale_free():
    torch.manual_seed(0)
    c1, c2 = np.random.default_rng(3).random((5, 2)) * 100, np.random.default_rng(4).random((6, 2)) * 100
    e1, e2 = (torch.as_tensor(build_graph(c)[1]) for c in (c1, c2))
    g1 = ObjectGraph(torch.rand(5, 4), torch.rand(5, 6), e1, torch.rand(len(e1), 4))
    g2 = ObjectGraph(torch.rand(6, 4), torch.rand(6, 6), e2, torch.rand(len(e2), 4))
    scale = torch.linspace(0.5, 20, 5)[:, None]  # per-object feature norms
    g1s = ObjectGraph(g1.boxes, g1.node_feat * scale, e1, g1.edge_feat)
    l2, raw = GraphMatcher(4, method="gmn", feature_norm="l2"), GraphMatcher(4, method="gmn", feature_norm="none")
    assert torch.allclose(l2(g1, g2).S, l2(g1s, g2).S, atol=1e-5)
    assert not torch.allclose(raw(g1, g2).S, raw(g1s, g2).S, atol=1e-3)
    with pytest.raises(ValueError, match="feature_norm"):
        GraphMatcher(4, feature_norm="l1")


def _perron_S(Mp, Me, e1, e2):
    """Independent reference: the explicit nm x nm affinity (M[(i,a),(i,a)] = Mp[i,a],
    M[(i,a),(j,b)] += Me[p,q] for edges p = i->j, q = a->b) and numpy's leading
    eigenvector, max-normalised (no code of objcd_ros.model involved)."""
    n, m = Mp.shape
    M = np.zeros((n * m, n * m))
    M[np.arange(n * m), np.arange(n * m)] = Mp.reshape(-1)
    for p, (i, j) in enumerate(e1):
        for q, (a, b) in enumerate(e2):
            M[i * m + a, j * m + b] += Me[p, q]
    vals, vecs = np.linalg.eig(M)
    v = np.abs(vecs[:, np.argmax(vals.real)].real).reshape(n, m)
    return v / v.max()


def test_edge_balance_scales_the_edge_term():
    """S of GMN equals the leading eigenvector of the affinity built here from the
    paper's formulas, with Me scaled by n m / (p q) when edge_balance is on and unscaled
    when off (features l2-normalised, affinities rectified, Lambda = [[A, B], [B, A]])."""
    rng = np.random.default_rng(5)
    c1, c2 = rng.random((6, 2)) * 100, rng.random((5, 2)) * 100
    e1, e2 = (build_graph(c)[1] for c in (c1, c2))
    X1, X2 = rng.normal(size=(6, 6)), rng.normal(size=(5, 6))
    H1, H2 = rng.normal(size=(len(e1), 4)), rng.normal(size=(len(e2), 4))
    A, B = np.eye(2) + 0.3 * rng.normal(size=(2, 2)), 0.3 * rng.normal(size=(2, 2))
    unit = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)  # noqa: E731
    Mp = np.maximum(unit(X1) @ unit(X2).T, 0)
    Me = np.maximum(unit(H1) @ np.block([[A, B], [B, A]]) @ unit(H2).T, 0)
    g1 = ObjectGraph(torch.rand(6, 4), torch.tensor(X1), torch.as_tensor(e1), torch.tensor(H1))
    g2 = ObjectGraph(torch.rand(5, 4), torch.tensor(X2), torch.as_tensor(e2), torch.tensor(H2))
    out = {}
    for balance, scale in ((True, 6 * 5 / (len(e1) * len(e2))), (False, 1.0)):
        m = GraphMatcher(4, method="gmn", edge_balance=balance, power_iterations=3000).double()
        with torch.no_grad():
            m.edge_affinity.A.copy_(torch.tensor(A))
            m.edge_affinity.B.copy_(torch.tensor(B))
            out[balance] = m(g1, g2).S.numpy()
        np.testing.assert_allclose(out[balance], _perron_S(Mp, scale * Me, e1, e2), atol=2e-4)
    assert np.abs(out[True] - out[False]).max() > 1e-2  # the two settings differ on this graph


def test_masks_of_boxes_cut_by_the_border_keep_their_geometry():
    from objcd_ros.model.masks import paste_masks

    m = torch.zeros(1, 7, 7)
    m[0, :, 4:] = 1.0  # right 3/7 of the box
    box = torch.tensor([[-50.0, 0.0, 50.0, 20.0]])  # left half outside the image
    mask = paste_masks(m, box, (20, 100))
    cols = np.nonzero(mask.any(0))[0]
    # the lit part of the box is x in about [7, 50): nothing at the image border
    assert 5 <= cols.min() <= 10 and cols.max() == 49
    inside = paste_masks(m, torch.tensor([[0.0, 0.0, 70.0, 20.0]]), (20, 100))
    assert np.nonzero(inside.any(0))[0].min() >= 35
