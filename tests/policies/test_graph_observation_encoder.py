"""GraphObservationEncoder: with a shared encoder, one call over all views equals one call
per view (outputs, node masks, per-view losses, gradients); errors name the view."""

from __future__ import annotations

import pytest
import torch
from torch_geometric.data import Batch, Data

from sir_pyg import constants as c
from sir_pyg.nn.scene_graph_encoder import SceneGraphEncoder
from sir_pyg.policies.graph_observation_encoder import GraphObservationEncoder

IN, GOAL = 6, 5


def _graph(n: int, gen: torch.Generator) -> Data:
    src, dst = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    keep = src != dst
    edge_index = torch.stack([src[keep], dst[keep]])
    relevant = torch.rand(n, generator=gen) < 0.4
    relevant[0] = True
    return Data(
        x=torch.randn(n, IN, generator=gen),
        edge_index=edge_index,
        edge_attr=torch.rand(edge_index.size(1), 1, generator=gen),
        relevant=relevant,
        k=relevant.sum().view(1),
        num_nodes=n,
    )


def _views(sizes: dict[str, list[int]], seed: int = 0) -> dict[str, Batch]:
    gen = torch.Generator().manual_seed(seed)
    return {v: Batch.from_data_list([_graph(n, gen) for n in ns]) for v, ns in sizes.items()}


def _per_view_reference(enc: GraphObservationEncoder, graphs: dict[str, Batch], goal):
    inner = enc.encoders[enc.views[0]]
    assert isinstance(inner, SceneGraphEncoder)
    return {
        v: inner(
            d.x, d.edge_index, d.batch, goal, edge_attr=d.edge_attr, k=d.k, relevant=d.relevant
        )
        for v, d in graphs.items()
    }


@pytest.mark.parametrize("variant", ["sir", "topk", "threshold", "none"])
def test_one_call_over_views_equals_one_call_per_view(variant: str) -> None:
    torch.manual_seed(0)
    kwargs = {"k": 3} if variant == "topk" else {}
    enc = GraphObservationEncoder(
        IN, GOAL, ["left", "right"], edge_dim=1, variant=variant, hidden_channels=16, **kwargs
    )
    # different node counts per view and per graph
    graphs = _views({"left": [4, 7, 5], "right": [6, 3, 8]})
    goal = torch.randn(3, GOAL, requires_grad=True)
    calls = []
    hook = enc.encoders["left"].register_forward_pre_hook(lambda *_: calls.append(1))
    out = enc(graphs, goal)
    hook.remove()
    assert len(calls) == 1  # one encoder call for both views
    ref = _per_view_reference(enc, graphs, goal)
    assert out.tokens.shape == (3, 2, enc.out_channels)
    for i, view in enumerate(["left", "right"]):
        torch.testing.assert_close(out.tokens[:, i], ref[view].embedding, atol=1e-5, rtol=1e-5)
        got, want = out.node_masks[view], ref[view].node_mask
        torch.testing.assert_close(got.score, want.score, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(got.weight, want.weight, atol=1e-5, rtol=1e-5)
        assert torch.equal(got.mask, want.mask)
        assert torch.equal(got.k, want.k)
        assert torch.equal(got.batch, graphs[view].batch)
        for name, value in ref[view].losses.items():
            torch.testing.assert_close(out.losses[f"{name}/{view}"], value)
    want_aux = sum(r.aux_loss for r in ref.values()) / 2
    torch.testing.assert_close(out.aux_loss, want_aux)
    if variant == "sir":
        assert {"histogram/left", "grounding/right"} <= set(out.losses)
    # gradients through the stacked call equal the per-view ones
    params = [p for p in enc.parameters() if p.requires_grad]
    loss = out.tokens.square().sum() + out.aux_loss
    got_grads = torch.autograd.grad(loss, [goal, *params], allow_unused=True)
    ref_loss = sum(r.embedding.square().sum() for r in ref.values()) + want_aux
    want_grads = torch.autograd.grad(ref_loss, [goal, *params], allow_unused=True)
    for g, w in zip(got_grads, want_grads):
        if w is None:
            assert g is None or not g.abs().any()
        else:
            torch.testing.assert_close(g, w, atol=1e-4, rtol=1e-4)


def test_separate_encoders_per_view_stay_separate() -> None:
    torch.manual_seed(0)
    enc = GraphObservationEncoder(IN, GOAL, ["a", "b"], shared=False, hidden_channels=16)
    graphs = _views({"a": [4, 5], "b": [4, 5]})
    graphs["b"] = graphs["a"]  # same graphs, different weights -> different tokens
    out = enc(graphs, torch.randn(2, GOAL))
    assert not torch.allclose(out.tokens[:, 0], out.tokens[:, 1])


def test_errors_name_the_view() -> None:
    enc = GraphObservationEncoder(IN, GOAL, ["left", "right"], hidden_channels=16)
    graphs = _views({"left": [4, 5], "right": [4, 5]})
    bad = graphs["right"].clone()
    bad.x = torch.randn(bad.num_nodes, IN + 1)
    with pytest.raises(ValueError, match=r"view 'right'.*7 channels"):
        enc({"left": graphs["left"], "right": bad}, torch.randn(2, GOAL))
    no_k = graphs["left"].clone()
    del no_k[c.K]
    with pytest.raises(ValueError, match=r"view 'left'.*`relevant` and `k`"):
        enc({"left": no_k, "right": graphs["right"]}, torch.randn(2, GOAL))
    with pytest.raises(KeyError, match="right"):
        enc({"left": graphs["left"]}, torch.randn(2, GOAL))
    # a view whose batch does not match the goal's rows: the per-view error, not a
    # confusing one about the stacked batch
    with pytest.raises(ValueError, match="goal"):
        enc(graphs, torch.randn(3, GOAL))
