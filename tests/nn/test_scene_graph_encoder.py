"""Properties of the SIR scene-graph encoder :class:`~sir_pyg.nn.SceneGraphEncoder`.

Every test builds fully connected scene graphs (no self loops) with the project schema
(``x``, ``edge_index``, ``edge_attr [E, 1]``, ``goal [1, G]``, ``k [1]``, ``relevant [N]``)
and batches them with :meth:`torch_geometric.data.Batch.from_data_list`.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import pytest
import torch
from torch import Tensor
from torch_geometric.data import Batch, Data

from sir_pyg import constants as c
from sir_pyg.nn.instruction_grounding_loss import (
    instruction_grounding_bce,
    instruction_grounding_loss,
)
from sir_pyg.nn.scene_graph_encoder import SceneGraphEncoder, SceneGraphEncoding
from sir_pyg.nn.soft_histogram_loss import soft_histogram_loss
from sir_pyg.nn.sparse_gatv2 import SparseGATv2

F_IN = 6
G_IN = 5
HIDDEN = 16
OUT = 8
K_FIXED = 3
LEARNED = (c.VARIANT_NAIVE, c.VARIANT_THRESHOLD, c.VARIANT_TOPK, c.VARIANT_SIR)
ALL_VARIANTS = (c.VARIANT_NONE, c.VARIANT_RANDOM, *LEARNED)
#: The auxiliary losses each variant must report (paper, table of sparsification ablations).
EXPECTED_LOSSES = {
    c.VARIANT_NONE: set(),
    c.VARIANT_RANDOM: set(),
    c.VARIANT_NAIVE: set(),
    c.VARIANT_THRESHOLD: {"histogram"},
    c.VARIANT_TOPK: {"histogram"},
    c.VARIANT_SIR: {"histogram", "grounding"},
}


# --- helpers (loops over graphs are fine in tests) ------------------------------------------


def fc_edge_index(n: int) -> Tensor:
    """``[2, n (n - 1)]`` edges of the complete digraph on ``n`` nodes, no self loops."""
    src, dst = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    off = src != dst
    return torch.stack([src[off], dst[off]])


def make_graph(n: int, gen: torch.Generator, k: int | None = None) -> Data:
    """A random fully connected scene graph; ``k`` defaults to the number of relevant nodes."""
    num_relevant = int(torch.randint(1, n + 1, (1,), generator=gen))
    relevant = torch.zeros(n, dtype=torch.bool)
    relevant[torch.randperm(n, generator=gen)[:num_relevant]] = True
    edge_index = fc_edge_index(n)
    return Data(
        x=torch.randn(n, F_IN, generator=gen),
        edge_index=edge_index,
        edge_attr=torch.rand(edge_index.size(1), 1, generator=gen),
        goal=torch.randn(1, G_IN, generator=gen),
        k=torch.tensor([num_relevant if k is None else k], dtype=torch.long),
        relevant=relevant,
    )


def make_batch(sizes: list[int], seed: int = 0, ks: list[int] | None = None) -> Batch:
    gen = torch.Generator().manual_seed(seed)
    graphs = [make_graph(n, gen, None if ks is None else ks[i]) for i, n in enumerate(sizes)]
    return Batch.from_data_list(graphs)


def random_sizes(gen: torch.Generator, low: int = 2, high: int = 12, max_graphs: int = 5) -> list:
    num_graphs = int(torch.randint(1, max_graphs + 1, (1,), generator=gen))
    return torch.randint(low, high + 1, (num_graphs,), generator=gen).tolist()


def make_encoder(variant: str, seed: int = 0, **kwargs: object) -> SceneGraphEncoder:
    torch.manual_seed(seed)
    options: dict[str, object] = {
        "hidden_channels": HIDDEN,
        "out_channels": OUT,
        "variant": variant,
        "k": K_FIXED if variant in (c.VARIANT_NAIVE, c.VARIANT_TOPK) else None,
        "heads": 2,
        "edge_dim": 1,
        "scorer_hidden_channels": HIDDEN,
        "scorer_heads": 2,
        "seed": seed,
    }
    options.update(kwargs)
    return SceneGraphEncoder(F_IN, G_IN, **options)  # type: ignore[arg-type]


def encode(encoder: SceneGraphEncoder, b: Batch, **override: object) -> SceneGraphEncoding:
    """``encoder(x, edge_index, batch, goal, edge_attr, k, relevant)`` with overrides."""
    args = {
        "x": b.x,
        "edge_index": b.edge_index,
        "batch": b.batch,
        "goal": b.goal,
        "edge_attr": b.edge_attr,
        "k": b.k,
        "relevant": b.relevant,
    }
    args.update(override)
    return encoder(**args)


def kept_per_graph(out: SceneGraphEncoding) -> Tensor:
    nm = out.node_mask
    return torch.zeros(nm.num_graphs, dtype=torch.long).index_add_(0, nm.batch, nm.mask.long())


def graph_sizes(b: Batch) -> Tensor:
    return torch.bincount(b.batch, minlength=b.num_graphs)


def perturb_removed(b: Batch, mask: Tensor, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """Copies of ``x`` and ``edge_attr`` with large random values on removed nodes/edges."""
    removed = ~mask
    x2 = b.x.clone()
    x2[removed] = 100.0 * torch.randn(int(removed.sum()), F_IN, generator=gen)
    touch = removed[b.edge_index[0]] | removed[b.edge_index[1]]
    attr2 = b.edge_attr.clone()
    attr2[touch] = 100.0 * torch.rand(int(touch.sum()), 1, generator=gen)
    return x2, attr2


def gatv2_layers(encoder: SceneGraphEncoder) -> list[SparseGATv2]:
    return [m for m in encoder.modules() if isinstance(m, SparseGATv2)]


def dense_at_any_size(encoder: SceneGraphEncoder) -> SceneGraphEncoder:
    """The GNN layers take the dense path on every fully connected batch: the test graphs
    are far below the default rule's crossover, where the layers would go sparse."""
    for m in gatv2_layers(encoder):
        m.dense_min_elements, m.dense_max_padding = 0, None
    return encoder


# --- 1. variants, losses ----------------------------------------------------------------------


@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_every_variant_runs_with_its_losses(variant: str) -> None:
    b = make_batch([3, 5, 1, 8], seed=1)
    encoder = make_encoder(variant)
    out = encoder.forward_data(b)
    assert isinstance(out, SceneGraphEncoding)
    assert out.embedding.shape == (4, OUT)
    assert out.node_embedding.shape == (b.num_nodes, HIDDEN)
    assert torch.isfinite(out.embedding).all()
    assert set(out.losses) == EXPECTED_LOSSES[variant]
    assert out.aux_loss.dim() == 0
    expected = torch.zeros(())
    if "histogram" in out.losses:
        expected = expected + 0.1 * out.losses["histogram"]  # default weight
    if "grounding" in out.losses:
        expected = expected + 1.0 * out.losses["grounding"]
    torch.testing.assert_close(out.aux_loss, expected, atol=1e-7, rtol=0)
    # forward_data is the same call as forward on the unpacked fields.
    torch.testing.assert_close(
        encode(make_encoder(variant), b).embedding, out.embedding, atol=1e-6, rtol=0
    )


def test_aux_loss_is_weighted_sum_and_losses_match_the_loss_functions() -> None:
    b = make_batch([4, 6, 2], seed=2)
    encoder = make_encoder(c.VARIANT_SIR, histogram_weight=0.3, grounding_weight=2.5)
    out = encoder.forward_data(b)
    nm = out.node_mask
    hist = soft_histogram_loss(nm.score, b.batch, c.HISTOGRAM_BINS, c.HISTOGRAM_SIGMA, 3)
    ground = instruction_grounding_loss(nm.weight, b.relevant, b.batch, 3)
    torch.testing.assert_close(out.losses["histogram"], hist)
    torch.testing.assert_close(out.losses["grounding"], ground)
    torch.testing.assert_close(out.aux_loss, 0.3 * hist + 2.5 * ground)
    assert out.losses["grounding"] > 0 and out.losses["histogram"] > 0


def test_bce_grounding_is_on_the_scores() -> None:
    b = make_batch([4, 6, 2], seed=2)
    encoder = make_encoder(c.VARIANT_SIR, grounding_weight=2.0, grounding_loss="bce")
    out = encoder.forward_data(b)
    ground = instruction_grounding_bce(out.node_mask.score, b.relevant, b.batch, 3)
    torch.testing.assert_close(out.losses["grounding"], ground)
    hist = out.losses["histogram"]
    torch.testing.assert_close(out.aux_loss, encoder.histogram_weight * hist + 2.0 * ground)
    assert "grounding_loss='bce'" in repr(encoder)
    with pytest.raises(ValueError, match=r"`grounding_loss` must be one of \('l1', 'bce'\)"):
        make_encoder(c.VARIANT_SIR, grounding_loss="mse")


# --- 2. removed nodes have no influence --------------------------------------------------------


@pytest.mark.parametrize("variant", (c.VARIANT_NONE, *LEARNED))
@torch.no_grad()
def test_removed_nodes_do_not_change_the_embedding(variant: str) -> None:
    gen = torch.Generator().manual_seed(3)
    encoder = make_encoder(variant).eval()
    total_removed = 0
    for trial in range(20):
        b = make_batch(random_sizes(gen), seed=100 + trial)
        out = encode(encoder, b)
        mask = out.node_mask.mask
        total_removed += int((~mask).sum())
        x2, attr2 = perturb_removed(b, mask, gen)
        emb2, node_emb2 = encoder.embed(x2, b.edge_index, out.node_mask, attr2)
        torch.testing.assert_close(emb2, out.embedding, atol=1e-6, rtol=0)
        torch.testing.assert_close(node_emb2[mask], out.node_embedding[mask], atol=1e-6, rtol=0)
    if variant == c.VARIANT_NONE:
        assert total_removed == 0
    else:
        assert total_removed > 0  # the property was exercised


@torch.no_grad()
def test_random_variant_forward_ignores_removed_nodes() -> None:
    # The random variant has no learned scorer: its mask depends only on the generator
    # (seeded at construction, not part of the state dict), so two encoders with the same
    # seed and weights draw the same masks in lockstep, whatever the node features.
    gen = torch.Generator().manual_seed(4)
    first = make_encoder(c.VARIANT_RANDOM, seed=7).eval()
    second = make_encoder(c.VARIANT_RANDOM, seed=7).eval()
    second.load_state_dict(first.state_dict())
    total_removed = 0
    for trial in range(10):
        b = make_batch(random_sizes(gen), seed=200 + trial)
        out = encode(first, b)
        total_removed += int((~out.node_mask.mask).sum())
        x2, attr2 = perturb_removed(b, out.node_mask.mask, gen)
        out2 = encode(second, b, x=x2, edge_attr=attr2)
        assert torch.equal(out2.node_mask.mask, out.node_mask.mask)
        torch.testing.assert_close(out2.embedding, out.embedding, atol=1e-6, rtol=0)
    assert total_removed > 0


def test_perturbing_a_kept_node_changes_the_embedding() -> None:
    # Control for the invariance tests: the embedding does depend on the kept nodes.
    b = make_batch([6, 5], seed=5)
    encoder = make_encoder(c.VARIANT_SIR).eval()
    with torch.no_grad():
        out = encode(encoder, b)
        x2 = b.x.clone()
        first_kept = int(out.node_mask.mask.nonzero()[0])
        x2[first_kept] += 1.0
        emb2, _ = encoder.embed(x2, b.edge_index, out.node_mask, b.edge_attr)
    graph = int(b.batch[first_kept])
    assert (emb2[graph] - out.embedding[graph]).abs().max() > 1e-4


# --- 3. batched == per graph ----------------------------------------------------------------


@pytest.mark.parametrize("variant", (c.VARIANT_NONE, *LEARNED))
@torch.no_grad()
def test_batched_equals_per_graph(variant: str) -> None:
    sizes = [1, 4, 7, 1, 2, 12, 5]
    ks = [3, 2, 4, 1, 5, 3, 5]  # some exceed the graph size: clipped
    gen = torch.Generator().manual_seed(6)
    graphs = [make_graph(n, gen, k) for n, k in zip(sizes, ks)]
    encoder = make_encoder(variant).eval()
    out = encoder.forward_data(Batch.from_data_list(graphs))
    start = 0
    for i, g in enumerate(graphs):
        single = encoder.forward_data(g)  # a bare Data: no batch vector
        rows = slice(start, start + g.num_nodes)
        torch.testing.assert_close(single.embedding[0], out.embedding[i], atol=1e-5, rtol=0)
        torch.testing.assert_close(
            single.node_mask.score, out.node_mask.score[rows], atol=1e-5, rtol=0
        )
        assert torch.equal(single.node_mask.mask, out.node_mask.mask[rows])
        assert int(single.node_mask.k) == int(out.node_mask.k[i])
        start += g.num_nodes


# --- 4. permutations -------------------------------------------------------------------------


@pytest.mark.parametrize("variant", (c.VARIANT_NONE, c.VARIANT_SIR))
@torch.no_grad()
def test_node_permutation_equivariance(variant: str) -> None:
    gen = torch.Generator().manual_seed(8)
    encoder = make_encoder(variant).eval()
    for trial in range(5):
        b = make_batch(random_sizes(gen, low=1), seed=300 + trial)
        sizes = graph_sizes(b).tolist()
        # perm[new] = old, within each graph; then shuffle the edge order too.
        blocks, offset = [], 0
        for n in sizes:
            blocks.append(offset + torch.randperm(n, generator=gen))
            offset += n
        perm = torch.cat(blocks)
        inv = torch.empty_like(perm)
        inv[perm] = torch.arange(perm.numel())
        edge_perm = torch.randperm(b.edge_index.size(1), generator=gen)
        out = encode(encoder, b)
        out2 = encode(
            encoder,
            b,
            x=b.x[perm],
            edge_index=inv[b.edge_index][:, edge_perm],
            edge_attr=b.edge_attr[edge_perm],
            relevant=b.relevant[perm],
        )
        torch.testing.assert_close(
            out2.node_mask.score, out.node_mask.score[perm], atol=1e-5, rtol=0
        )
        assert torch.equal(out2.node_mask.mask, out.node_mask.mask[perm])
        torch.testing.assert_close(out2.embedding, out.embedding, atol=1e-5, rtol=0)
        torch.testing.assert_close(out2.node_embedding, out.node_embedding[perm], atol=1e-5, rtol=0)
        for key, loss in out.losses.items():
            torch.testing.assert_close(out2.losses[key], loss, atol=1e-6, rtol=0)


# --- 5. gradients ---------------------------------------------------------------------------


@pytest.mark.parametrize("variant", LEARNED)
def test_gradients_reach_scorer_scores_and_gnn(variant: str) -> None:
    b = make_batch([5, 8, 1, 3], seed=9)
    encoder = make_encoder(variant)
    out = encode(encoder, b)
    score = out.node_mask.score
    score.retain_grad()
    (out.embedding.sum() + out.aux_loss).backward()

    assert score.grad is not None and torch.isfinite(score.grad).all()
    removed = ~out.node_mask.mask
    assert removed.any(), "the test needs removed nodes"
    # Straight-through: every node's score gets a gradient, removed nodes included.
    assert (score.grad != 0).all(), score.grad
    assert encoder.scorer is not None
    for name, p in encoder.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max() > 0, name  # scorer and GNN alike


@pytest.mark.parametrize("variant", (c.VARIANT_NONE, c.VARIANT_RANDOM))
def test_gnn_gradients_without_a_scorer(variant: str) -> None:
    b = make_batch([5, 8, 1, 3], seed=10)
    encoder = make_encoder(variant)
    assert encoder.scorer is None
    out = encode(encoder, b)
    (out.embedding.sum() + out.aux_loss).backward()
    for name, p in encoder.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max() > 0, name


def test_removed_node_score_gradient_flows_only_through_straight_through() -> None:
    # A removed node contributes nothing to the forward value, yet its score's gradient
    # equals the gradient w.r.t. its (zero) weight: d NW / d NS = 1.
    b = make_batch([6, 7], seed=11)
    encoder = make_encoder(c.VARIANT_NAIVE)
    out = encode(encoder, b)
    nm = out.node_mask
    grad_score, grad_weight = torch.autograd.grad(out.embedding.sum(), (nm.score, nm.weight))
    removed = ~nm.mask
    assert removed.any()
    assert (nm.weight[removed] == 0).all()
    # Every score's gradient is its weight's (the scorer sees nothing else here).
    torch.testing.assert_close(grad_score, grad_weight)
    assert (grad_score[removed] != 0).all()


# --- 6. dense fast path vs sparse path ------------------------------------------------------


@pytest.mark.parametrize("variant", (c.VARIANT_NONE, c.VARIANT_THRESHOLD, c.VARIANT_SIR))
def test_dense_fast_path_matches_sparse_path(variant: str) -> None:
    b = make_batch([1, 3, 6, 9, 4, 2], seed=12)
    dense = dense_at_any_size(make_encoder(variant))
    sparse = copy.deepcopy(dense)
    for m in sparse.modules():
        if isinstance(m, SparseGATv2):
            m.fast_path = False

    outs = []
    for encoder in (dense, sparse):
        out = encode(encoder, b)
        if out.node_mask.score.requires_grad:
            out.node_mask.score.retain_grad()
        (out.embedding.sum() + out.aux_loss).backward()
        outs.append(out)
    assert [m.last_path for m in gatv2_layers(dense)] == ["dense", "dense"]
    assert [m.last_path for m in gatv2_layers(sparse)] == ["sparse", "sparse"]

    torch.testing.assert_close(outs[0].embedding, outs[1].embedding, atol=1e-5, rtol=0)
    torch.testing.assert_close(outs[0].node_embedding, outs[1].node_embedding, atol=1e-5, rtol=0)
    assert torch.equal(outs[0].node_mask.mask, outs[1].node_mask.mask)
    if outs[0].node_mask.score.requires_grad:
        torch.testing.assert_close(
            outs[0].node_mask.score.grad, outs[1].node_mask.score.grad, atol=1e-5, rtol=0
        )
    sparse_params = dict(sparse.named_parameters())
    for name, p in dense.named_parameters():
        q = sparse_params[name]
        assert p.grad is not None and q.grad is not None, name
        torch.testing.assert_close(p.grad, q.grad, atol=1e-5, rtol=1e-5, msg=name)


@torch.no_grad()
def test_non_fully_connected_batch_takes_the_sparse_path() -> None:
    b = make_batch([4, 5], seed=13)
    keep = torch.ones(b.edge_index.size(1), dtype=torch.bool)
    keep[0] = False  # drop one edge: no longer a complete digraph
    encoder = dense_at_any_size(make_encoder(c.VARIANT_SIR).eval())
    encode(encoder, b, edge_index=b.edge_index[:, keep], edge_attr=b.edge_attr[keep])
    assert [m.last_path for m in gatv2_layers(encoder)] == ["sparse", "sparse"]
    encode(encoder, b)
    assert [m.last_path for m in gatv2_layers(encoder)] == ["dense", "dense"]


# --- 7. kept-node counts ----------------------------------------------------------------------


@torch.no_grad()
def test_kept_node_counts_per_variant() -> None:
    gen = torch.Generator().manual_seed(14)
    encoders = {v: make_encoder(v).eval() for v in ALL_VARIANTS}
    random_fixed = make_encoder(c.VARIANT_RANDOM, k=2).eval()
    for trial in range(8):
        sizes = random_sizes(gen, low=1, max_graphs=6)
        ks = torch.randint(1, 8, (len(sizes),), generator=gen).tolist()
        b = make_batch(sizes, seed=400 + trial, ks=ks)
        n = graph_sizes(b)
        k = b.k
        for variant, encoder in encoders.items():
            out = encode(encoder, b)
            kept = kept_per_graph(out)
            assert torch.equal(out.node_mask.k, kept), variant
            if variant in (c.VARIANT_SIR, c.VARIANT_RANDOM):
                assert torch.equal(kept, torch.minimum(k, n)), variant
            elif variant in (c.VARIANT_TOPK, c.VARIANT_NAIVE):
                assert torch.equal(kept, n.clamp(max=K_FIXED)), variant
            elif variant == c.VARIANT_THRESHOLD:
                assert (kept >= 1).all()
                above = torch.zeros_like(n).index_add_(
                    0, b.batch, (out.node_mask.score > 0.5).long()
                )
                assert torch.equal(kept, above.clamp(min=1))
            else:
                assert torch.equal(kept, n) and out.node_mask.mask.all()
        # A fixed k in the constructor overrides the per-graph k for 'random'.
        assert torch.equal(kept_per_graph(encode(random_fixed, b)), n.clamp(max=2))


@torch.no_grad()
def test_sir_keeps_the_top_scored_nodes() -> None:
    b = make_batch([7, 4, 9], seed=15)
    out = encode(make_encoder(c.VARIANT_SIR).eval(), b)
    nm = out.node_mask
    for g in range(b.num_graphs):
        sel = b.batch == g
        score, mask = nm.score[sel], nm.mask[sel]
        if (~mask).any():
            assert score[mask].min() > score[~mask].max()
        torch.testing.assert_close(nm.weight[sel], score * mask)


@torch.no_grad()
def test_random_variant_masks_vary_and_are_reproducible() -> None:
    b = make_batch([10, 10, 10], seed=16, ks=[3, 3, 3])
    first, second = make_encoder(c.VARIANT_RANDOM, seed=5), make_encoder(c.VARIANT_RANDOM, seed=5)
    masks = [encode(first, b).node_mask.mask for _ in range(3)]
    again = [encode(second, b).node_mask.mask for _ in range(3)]
    assert all(torch.equal(m, a) for m, a in zip(masks, again))
    assert not all(torch.equal(masks[0], m) for m in masks[1:])
    assert (encode(first, b).node_mask.score == 1).all()  # NS = 1, no scorer


# --- 8. errors -------------------------------------------------------------------------------


def test_constructor_errors() -> None:
    with pytest.raises(ValueError, match="`variant` must be one of"):
        make_encoder("bogus")
    for variant in (c.VARIANT_NAIVE, c.VARIANT_TOPK):
        with pytest.raises(ValueError, match="keeps a fixed number of nodes: pass `k`"):
            make_encoder(variant, k=None)
    with pytest.raises(ValueError, match="`k` must be >= 1"):
        make_encoder(c.VARIANT_TOPK, k=0)
    with pytest.raises(ValueError, match="`hidden_channels` must be >= 1"):
        make_encoder(c.VARIANT_SIR, hidden_channels=0)
    for bad in (0, -2):
        with pytest.raises(ValueError, match="`out_channels` must be None or >= 1"):
            make_encoder(c.VARIANT_SIR, out_channels=bad)
    assert make_encoder(c.VARIANT_SIR, out_channels=None).out_channels == HIDDEN


def test_forward_errors() -> None:
    b = make_batch([3, 4], seed=17)
    sir = make_encoder(c.VARIANT_SIR)
    nan_x = b.x.clone()
    nan_x[1, 2] = float("nan")
    nan_goal = b.goal.clone()
    nan_goal[0, 0] = float("nan")
    cases: list[tuple[dict[str, object], str]] = [
        ({"k": None}, "variant 'sir' keeps the task-specific k"),
        ({"relevant": None}, "needs `relevant`"),
        ({"relevant": b.relevant.long()}, "`relevant` must be a bool tensor"),
        ({"relevant": b.relevant[:-1]}, r"`relevant` must have shape \[7\]"),
        ({"relevant": b.relevant.view(1, -1)}, "`relevant` must have shape"),
        ({"goal": b.goal[:, :-1]}, "`goal` must have shape"),
        ({"goal": b.goal[:1]}, r"`goal` must have shape \[2, 5\]"),
        ({"goal": b.goal[0]}, "`goal` must have shape"),
        ({"x": b.x[:, :-1]}, r"`x` must be a float tensor \[N, 6\]"),
        ({"x": b.x.long()}, "`x` must be a float tensor"),
        ({"x": nan_x}, "`x` contains 1 non-finite"),
        ({"goal": nan_goal}, "`goal` contains 1 non-finite"),
        ({"k": b.k[:1]}, r"`k` must have shape \[2\]"),
        ({"k": b.k.view(2, 1)}, "`k` must have shape"),
        ({"k": b.k.float()}, "`k` must be a long tensor"),
        ({"k": torch.tensor([0, 2])}, "`k` must be >= 1 for every graph"),
        ({"edge_attr": b.edge_attr[:-1]}, "`edge_attr` has"),
        ({"edge_index": b.edge_index.float()}, "`edge_index` must be a long tensor"),
        ({"edge_index": b.edge_index[:1]}, r"`edge_index` must have shape \[2, \*\]"),
        ({"edge_index": b.edge_index + 1}, r"outside \[0, 7\): min 1, max 7"),
        ({"edge_index": b.edge_index - 1}, r"outside \[0, 7\): min -1"),
    ]
    # The same ValueErrors with and without a node mask (the mask indexes with edge_index
    # before the GNN layers would check it).
    for encoder in (sir, make_encoder(c.VARIANT_NONE)):
        for override, pattern in cases:
            missing_k = "k" in override and override["k"] is None
            if encoder.variant == c.VARIANT_NONE and (missing_k or "relevant" in override):
                continue  # 'none' needs neither k nor relevant (a given k is still checked)
            with pytest.raises(ValueError, match=pattern):
                encode(encoder, b, **override)


def test_other_input_errors() -> None:
    b = make_batch([3, 4], seed=18)
    random = make_encoder(c.VARIANT_RANDOM)
    with pytest.raises(ValueError, match="variant 'random' needs `k`"):
        encode(random, b, k=None)
    # Empty batch.
    sir = make_encoder(c.VARIANT_SIR)
    with pytest.raises(ValueError, match="is empty"):
        sir(
            torch.zeros(0, F_IN),
            torch.zeros(2, 0, dtype=torch.long),
            torch.zeros(0, dtype=torch.long),
            torch.zeros(0, G_IN),
            k=torch.zeros(0, dtype=torch.long),
            relevant=torch.zeros(0, dtype=torch.bool),
        )
    # An unsorted batch vector / a graph without nodes.
    with pytest.raises(ValueError, match="sorted"):
        encode(sir, b, batch=b.batch.flip(0))
    with pytest.raises(ValueError, match="no `goal` field"):
        sir.forward_data(Data(x=b.x, edge_index=b.edge_index))


def _expect(message: str, call: Callable[[], object], error: type[Exception] = ValueError) -> None:
    with pytest.raises(error) as info:
        call()
    assert str(info.value) == message


def test_edges_between_graphs_of_the_batch_are_refused() -> None:
    """Issue 21, finding 6: each scene graph is encoded on its own, so an edge from one
    graph of the batch to another is refused, naming the first such edge."""
    b = make_batch([3, 4], seed=19)  # nodes 0-2: graph 0, nodes 3-6: graph 1
    ei = b.edge_index.clone()
    ei[:, 4] = torch.tensor([1, 5])  # graph 0 -> graph 1
    ei[:, 9] = torch.tensor([6, 0])  # graph 1 -> graph 0, later
    message = (
        "`edge_index` connects different graphs of the batch: edge 4 (1 -> 5) goes from "
        "graph 0 to graph 1; edges must stay inside one scene graph (batch[src] == batch[dst])"
    )
    for variant in (c.VARIANT_SIR, c.VARIANT_NONE):
        _expect(message, lambda v=variant: encode(make_encoder(v), b, edge_index=ei))
    ei[:, 4] = b.edge_index[:, 4]
    _expect(
        message.replace("edge 4 (1 -> 5) goes from graph 0 to graph 1", "edge 9 (6 -> 0) goes "
                        "from graph 1 to graph 0"),
        lambda: encode(make_encoder(c.VARIANT_SIR), b, edge_index=ei),
    )  # fmt: skip
    encode(make_encoder(c.VARIANT_SIR), b)  # the batch itself is fine


def test_cross_graph_check_is_skipped_while_tracing(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """No host sync for it under torch.compile: with `tracing()` true the check is off."""
    import sir_pyg.nn.scene_graph_encoder as module

    b = make_batch([3, 4], seed=20)
    ei = b.edge_index.clone()
    ei[:, 0] = torch.tensor([0, 3])
    encoder = make_encoder(c.VARIANT_NONE)
    with pytest.raises(ValueError, match="connects different graphs"):
        encode(encoder, b, edge_index=ei)
    monkeypatch.setattr(module, "tracing", lambda: True)
    encoder._check_inputs(b.x, ei, b.batch, b.goal, b.edge_attr, b.k, b.relevant)


def test_cross_graph_check_has_no_graph_break_under_compile() -> None:
    torch._dynamo.reset()
    b = make_batch([3, 4], seed=21)
    ei = b.edge_index.clone()
    ei[:, 0] = torch.tensor([0, 3])
    encoder = make_encoder(c.VARIANT_NONE)
    check = torch.compile(encoder._check_inputs, fullgraph=True, backend="eager")
    assert check(b.x, ei, b.batch, b.goal, b.edge_attr, b.k, b.relevant) == b.num_graphs
    torch._dynamo.reset()


def test_wrong_dtypes_devices_and_meta_tensors_are_refused_by_name() -> None:
    b = make_batch([3, 4], seed=22)
    sir = make_encoder(c.VARIANT_SIR)
    why = "(the dtype of the encoder's parameters)"
    meta_tail = "no data); its values are read, so it must be on a real device (cpu, cuda, ...)"
    cases: list[tuple[dict[str, object], str]] = [
        ({"x": b.x.double()}, f"`x` has dtype torch.float64, expected torch.float32 {why}"),
        ({"x": b.x.half()}, f"`x` has dtype torch.float16, expected torch.float32 {why}"),
        (
            {"goal": b.goal.double()},
            f"`goal` has dtype torch.float64, expected torch.float32 {why}",
        ),
        (
            {"edge_attr": b.edge_attr.half()},
            f"`edge_attr` has dtype torch.float16, expected torch.float32 {why}",
        ),
        ({"x": b.x.to("meta")}, f"`x` is a meta tensor (shape [7, {F_IN}], {meta_tail}"),
        ({"batch": b.batch.to("meta")}, f"`batch` is a meta tensor (shape [7], {meta_tail}"),
        (
            {"edge_index": b.edge_index.to("meta")},
            f"`edge_index` is a meta tensor (shape [2, 18], {meta_tail}",
        ),
        ({"goal": b.goal.to("meta")}, f"`goal` is a meta tensor (shape [2, {G_IN}], {meta_tail}"),
        ({"k": b.k.to("meta")}, f"`k` is a meta tensor (shape [2], {meta_tail}"),
    ]
    for override, message in cases:
        _expect(message, lambda o=override: encode(sir, b, **o))
    _expect(
        "`goal` must be a torch.Tensor, got list", lambda: encode(sir, b, goal=[[0.0]]), TypeError
    )
    double = make_encoder(c.VARIANT_SIR).double()
    encode(double, b, x=b.x.double(), goal=b.goal.double(), edge_attr=b.edge_attr.double())
    on_meta = make_encoder(c.VARIANT_SIR).to("meta")
    _expect(
        "`x` is on device cpu, expected meta (the device of the encoder's parameters)",
        lambda: encode(on_meta, b),
    )


# --- 9. training sanity ----------------------------------------------------------------------


def flagged_batch(num_graphs: int, gen: torch.Generator) -> Batch:
    """Graphs whose relevant nodes carry a +1 flag in feature 0 (-1 otherwise)."""
    graphs = []
    for _ in range(num_graphs):
        n = int(torch.randint(5, 11, (1,), generator=gen))
        g = make_graph(n, gen, k=None)
        relevant = torch.zeros(n, dtype=torch.bool)
        num_relevant = int(torch.randint(1, 4, (1,), generator=gen))
        relevant[torch.randperm(n, generator=gen)[:num_relevant]] = True
        g.relevant = relevant
        g.k = torch.tensor([int(relevant.sum())])
        g.x[:, 0] = relevant.float() * 2 - 1
        graphs.append(g)
    return Batch.from_data_list(graphs)


def precision(out: SceneGraphEncoding, relevant: Tensor) -> float:
    kept = out.node_mask.mask
    return float((kept & relevant).sum()) / float(kept.sum())


@pytest.mark.parametrize("grounding_loss", ["l1", "bce"])
def test_training_grounds_the_kept_nodes(grounding_loss: str) -> None:
    gen = torch.Generator().manual_seed(19)
    train, held_out = flagged_batch(32, gen), flagged_batch(32, gen)
    encoder = make_encoder(
        c.VARIANT_SIR,
        hidden_channels=32,
        scorer_hidden_channels=32,
        out_channels=None,
        grounding_loss=grounding_loss,
    )
    with torch.no_grad():
        init = encoder.forward_data(held_out)
    before = precision(init, held_out.relevant)
    optimizer = torch.optim.AdamW(encoder.parameters(), lr=1e-3)
    for _ in range(150):
        optimizer.zero_grad()
        out = encoder.forward_data(train)
        out.aux_loss.backward()
        optimizer.step()
    with torch.no_grad():
        after_out = encoder.forward_data(held_out)
    after = precision(after_out, held_out.relevant)
    assert before < 0.6, before
    assert after > 0.9, (before, after)
    assert after_out.losses["grounding"] < 0.5 * init.losses["grounding"]


# --- 10. repr -------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_repr_names_the_variant(variant: str) -> None:
    text = repr(make_encoder(variant))
    assert text.startswith("SceneGraphEncoder(")
    assert f"variant={variant!r}" in text


# --- compiled inference -------------------------------------------------------------------------


def _failing_backend(gm, example_inputs):  # type: ignore[no-untyped-def]
    raise RuntimeError("no compiler on this machine")


def test_compiled_encoder_falls_back_to_eager_with_a_warning() -> None:
    enc = make_encoder(c.VARIANT_SIR).eval()
    b = make_batch([4, 6], seed=1)
    with torch.no_grad():
        want = encode(enc, b)
        assert not enc.compiled
        assert enc.compile_for_inference(backend=_failing_backend) and enc.compiled
        assert not any("compiled" in key for key in enc.state_dict())  # not part of the model
        enc.train()  # training-mode calls stay eager: no warning, nothing given up
        encode(enc, b)
        assert enc.compiled
        enc.eval()
        with pytest.warns(RuntimeWarning, match="compiled encoder failed.*encoding eagerly"):
            got = encode(enc, b)
        assert not enc.compiled  # given up once, no warning on every call
    torch.testing.assert_close(got.embedding, want.embedding)
    torch.testing.assert_close(got.node_mask.mask, want.node_mask.mask)
    torch.testing.assert_close(got.losses["grounding"], want.losses["grounding"])


def test_random_variant_is_not_compiled() -> None:
    enc = make_encoder(c.VARIANT_RANDOM).eval()
    assert not enc.compile_for_inference(backend=_failing_backend) and not enc.compiled


@pytest.mark.parametrize(
    "variant", [c.VARIANT_SIR, c.VARIANT_NONE, c.VARIANT_NAIVE, c.VARIANT_TOPK]
)
def test_compiled_part_traces_as_one_graph(variant: str) -> None:
    # The host syncs (graph count, largest graph) happen before `_encode`, so Dynamo
    # takes it whole: one graph, no Python between compiled pieces. (`threshold` keeps a
    # data-dependent number of nodes, a dynamic-shape operator: it breaks there.)
    enc = make_encoder(variant).eval()
    b = make_batch([8, 5])
    args = (b.x, b.edge_index, b.batch, b.goal, b.edge_attr, b.k, 2, 8)
    with torch.no_grad():
        explained = torch._dynamo.explain(enc._encode)(*args)
    assert explained.graph_break_count == 0, explained.break_reasons
    assert explained.graph_count == 1


@pytest.mark.slow
@pytest.mark.parametrize("variant", [c.VARIANT_SIR, c.VARIANT_NONE])
def test_compiled_encoder_equals_eager_on_graphs_of_any_size(variant: str) -> None:
    enc = make_encoder(variant).eval()
    batches = [make_batch(sizes, seed=i) for i, sizes in enumerate([[5], [3, 8], [2, 9, 4], [7]])]
    with torch.no_grad():
        want = [encode(enc, b) for b in batches]
        assert enc.compile_for_inference()
        got = [encode(enc, b) for b in batches]
    assert enc.compiled  # no fallback, not even to the plain Inductor settings:
    assert enc.__dict__["_compiled_encode"].settings["options"] == {"cpp_wrapper": True}
    for w, g in zip(want, got):
        torch.testing.assert_close(g.embedding, w.embedding, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(g.node_embedding, w.node_embedding, atol=1e-5, rtol=1e-5)
        assert torch.equal(g.node_mask.mask, w.node_mask.mask)
        torch.testing.assert_close(g.node_mask.weight, w.node_mask.weight)
