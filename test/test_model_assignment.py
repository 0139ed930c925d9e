"""Issue 16 item 3: the epipolar spread of the node affinity (``affinity_mu``) and the assignment
scores of the graph-matching methods (``assignment_node_weight``, ``assignment_gate_weight``)."""
import numpy as np
import pytest
import torch

from objcd_ros.geometry import fundamental_from_poses
from objcd_ros.model.config import ModelConfig
from objcd_ros.model.graphs import build_graph
from objcd_ros.model.matching import GraphMatcher, ObjectGraph, mutual_matches


def _unit(*v):
    x = torch.tensor(v, dtype=torch.float64)
    return x / x.norm()


def test_affinity_mu_lets_the_epipolar_term_overrule_a_small_appearance_lead():
    """Live candidate 'off' looks a little more like the keyframe object (cos 0.99 against 0.95) but
    lies half a box off its epipolar line. At mu 2 the weight exp(-0.5^2 / 8) = 0.97 cannot undo
    the appearance lead, so the pair goes to 'off'; at affinity_mu 0.3 (0.25) it goes to 'on'.
    The gate keeps mu: its logits are the same either way."""
    K = np.array([[500.0, 0, 320], [0, 500, 180], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.0, -1.0, 0.0]  # vertical epipolar lines
    F = torch.as_tensor(fundamental_from_poses(K, K, T))
    kb = torch.tensor([[180.0, 150, 220, 190]], dtype=torch.float64)
    lb = torch.tensor([[180.0, 60, 220, 100], [200, 60, 240, 100]], dtype=torch.float64)  # on, off the line
    k = _unit(1.0, 0.0, 0.0, 0.0)[None]
    live = torch.stack([_unit(0.95, np.sqrt(1 - 0.95 ** 2), 0, 0), _unit(0.99, 0, np.sqrt(1 - 0.99 ** 2), 0)])
    no_e = torch.zeros((0, 2), dtype=torch.long)
    g1 = ObjectGraph(kb, k, no_e, torch.zeros(0, 4, dtype=torch.float64))
    g2 = ObjectGraph(lb, live, no_e, torch.zeros(0, 4, dtype=torch.float64))
    outs = {}
    for amu in (0.0, 0.3):
        m = GraphMatcher(4, method="enn", mu=2.0, affinity_mu=amu).double()
        outs[amu] = m(g1, g2, F)
        assert outs[amu].D[0, 1] == pytest.approx(0.5, abs=0.02)
    assert mutual_matches(outs[0.0].S, 0.0)[0].tolist() == [[0, 1]]  # mu 2: appearance wins, wrong partner
    assert mutual_matches(outs[0.3].S, 0.0)[0].tolist() == [[0, 0]]  # sharper epipolar term: the right one
    assert torch.allclose(outs[0.0].gate_logits, outs[0.3].gate_logits)


def _problem(seed, n=7, m=6):
    rng = np.random.default_rng(seed)
    c1, c2 = rng.random((n, 2)) * 400, rng.random((m, 2)) * 400
    b1 = torch.as_tensor(np.hstack([c1 - 10, c1 + 10]))
    b2 = torch.as_tensor(np.hstack([c2 - 10, c2 + 10]))
    e1, e2 = (torch.as_tensor(build_graph(c, "delaunay")[1]) for c in (c1, c2))
    f1, f2 = (torch.as_tensor(rng.normal(size=(k, 8))) for k in (n, m))
    f2[: min(n, m)] += 1.5 * f1[: min(n, m)]  # some true structure
    h1, h2 = (torch.as_tensor(rng.normal(size=(len(e), 8))) for e in (e1, e2))
    return ObjectGraph(b1, f1, e1, h1), ObjectGraph(b2, f2, e2, h2)


def _pairs(matcher, g1, g2, method):
    out = matcher(g1, g2, method=method)
    return mutual_matches(out.S if out.A is None else out.A, 0.0, out.P)[0].tolist(), out


def test_assignment_weights_take_the_pairs_from_the_node_affinity_or_the_gate():
    """With assignment_node_weight large, EGMNet-DT's pairs are ENN's (the mutual argmax of Mp); with
    assignment_gate_weight large they are the mutual argmax of the gate's logits. Without them (the
    paper) they come from the spectral S, which differs from both on this problem."""
    with torch.no_grad():
        for seed in range(40):
            g1, g2 = _problem(seed)
            paper = GraphMatcher(8, method="egmnet_dt").double()
            dt, out = _pairs(paper, g1, g2, "egmnet_dt")
            enn, _ = _pairs(paper, g1, g2, "enn")
            gate = mutual_matches(out.gate_logits, 0.0, out.P)[0].tolist()
            if dt != enn and dt != gate:
                break
        else:
            pytest.fail("no problem where the spectral pairs differ from the node and gate pairs")
        assert out.A is None
        node = GraphMatcher(8, method="egmnet_dt", assignment_node_weight=100.0).double()
        node.load_state_dict(paper.state_dict())
        assert _pairs(node, g1, g2, "egmnet_dt")[0] == enn
        by_gate = GraphMatcher(8, method="egmnet_dt", assignment_gate_weight=100.0).double()
        by_gate.load_state_dict(paper.state_dict())
        assert _pairs(by_gate, g1, g2, "egmnet_dt")[0] == gate
        # nn / enn are untouched by the assignment weights
        assert _pairs(by_gate, g1, g2, "enn")[0] == enn and _pairs(by_gate, g1, g2, "enn")[1].A is None


@pytest.mark.parametrize("key", ["affinity_mu", "assignment_node_weight", "assignment_gate_weight"])
def test_assignment_keys_are_checked(key):
    for bad in (-1.0, float("nan"), 1e9):
        with pytest.raises(ValueError, match=key):
            ModelConfig(**{key: bad})
