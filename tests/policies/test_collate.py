"""collate_one equals PyG's Batch.from_data_list for one graph, records included."""

from __future__ import annotations

import pytest
import torch
from torch_geometric.data import Batch, Data

from sir_pyg.policies.agent import collate_one, collate_sample


def _assert_same_batch(got: Batch, want: Batch) -> None:
    assert type(got) is type(want)
    assert set(got.keys()) == set(want.keys())
    for key in want.keys():  # noqa: SIM118 (iterating a Data yields (key, value) pairs)
        a, b = got[key], want[key]
        if isinstance(b, torch.Tensor):
            assert isinstance(a, torch.Tensor) and a.dtype == b.dtype, key
            assert torch.equal(a, b), key
        else:
            assert a == b, key
    assert got.num_graphs == want.num_graphs == 1
    assert set(got._slice_dict) == set(want._slice_dict)
    for key, value in want._slice_dict.items():
        assert torch.equal(got._slice_dict[key], value), key
    for key, value in want._inc_dict.items():
        if value is None:
            assert got._inc_dict[key] is None, key
        else:
            assert torch.equal(got._inc_dict[key], value), key


def _scene_graph(n: int = 5) -> Data:
    src, dst = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    keep = src != dst
    return Data(
        x=torch.randn(n, 7),
        edge_index=torch.stack([src[keep], dst[keep]]),
        edge_attr=torch.rand(int(keep.sum()), 1),
        label=torch.arange(n),
        names=[f"obj_{i}" for i in range(n)],
        relevant=torch.arange(n) < 2,
        k=torch.tensor([2]),
        goal=torch.randn(1, 16),
        proprio=torch.randn(1, 9),
    )


@pytest.mark.parametrize(
    "make",
    [
        _scene_graph,
        lambda: _scene_graph(1),
        lambda: Data(x=torch.randn(3, 2), step=torch.tensor(4), task="lift_red_cube"),
        lambda: Data(pos=torch.randn(4, 3), num_nodes=4),
        lambda: Data(goal=torch.randn(1, 8)),  # no node count at all
    ],
)
def test_collate_one_equals_pyg(make) -> None:  # type: ignore[no-untyped-def]
    data = make()
    before = data.clone()
    got, want = collate_one(data), Batch.from_data_list([data])
    _assert_same_batch(got, want)
    # the input is untouched and shares no storage with the batch
    for key, value in before.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(data[key], value)
            assert got[key].data_ptr() != data[key].data_ptr() or value.numel() == 0
    # round trip, as PyG's (which gives 0-d tensors back as [1])
    back, pyg_back = got.to_data_list()[0], want.to_data_list()[0]
    assert set(back.keys()) == set(data.keys())
    for key in data.keys():  # noqa: SIM118
        v = pyg_back[key]
        assert torch.equal(back[key], v) if isinstance(v, torch.Tensor) else back[key] == v


def test_collate_sample_of_views_and_unusual_data() -> None:
    views = {"left": _scene_graph(4), "right": _scene_graph(6)}
    out = collate_sample(views)
    assert isinstance(out, dict) and set(out) == {"left", "right"}
    for view, g in views.items():
        _assert_same_batch(out[view], Batch.from_data_list([g]))
    # a nested value takes PyG's own collate path (same result by construction)
    odd = Data(x=torch.randn(2, 3), meta={"a": torch.ones(1)})
    assert collate_one(odd).meta == Batch.from_data_list([odd]).meta
