"""ViewNodes: the per-view node set between ExtractInstances and the graph builders."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch

from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.transforms import AddBoxFeatures, ExtractInstances, ViewNodes


def make() -> ViewNodes:
    return ViewNodes(instance=torch.tensor([2, 5]), box=torch.zeros(2, 4), names=["a", "b"])


def test_attribute_and_item_access_are_one_entry() -> None:
    view = make()
    view.x_box = torch.ones(2, 10)
    assert view["x_box"] is view.x_box and "x_box" in view
    view["label"] = torch.tensor([0, 1])
    assert torch.equal(view.label, torch.tensor([0, 1]))
    del view.label
    assert "label" not in view
    assert view.num_nodes == 2


def test_missing_field_names_the_field_and_the_known_ones() -> None:
    with pytest.raises(AttributeError, match=r"no field 'mask' \(fields: \['box', 'instance'"):
        _ = make().mask
    with pytest.raises(AttributeError):
        del make().mask
    assert getattr(make(), "mask", None) is None  # hasattr/getattr defaults work


def test_copy_is_shallow_and_clone_is_deep() -> None:
    view = make()
    shallow = copy.copy(view)
    assert type(shallow) is ViewNodes and shallow is not view
    shallow.extra = 1
    assert "extra" not in view  # new fields stay on the copy
    assert shallow.box is view.box  # tensors are shared
    deep = view.clone()
    assert type(deep) is ViewNodes
    deep.box.add_(1)
    deep.names.append("c")
    assert float(view.box.sum()) == 0 and view.names == ["a", "b"]


def test_pickle_round_trip_keeps_type_and_fields() -> None:
    view = make()
    back = pickle.loads(pickle.dumps(view))
    assert type(back) is ViewNodes and back.keys() == view.keys()
    assert torch.equal(back.instance, view.instance) and back.names == view.names


def test_repr_lists_fields_with_shapes() -> None:
    assert repr(make()) == "ViewNodes(instance=[2], box=[2, 4], names=[2])"


def test_extract_instances_returns_view_nodes_and_transforms_accept_data_views() -> None:
    from torch_geometric.data import Data

    views = ExtractInstances()(synthetic_observation(seed=0, num_objects=3, size=48))
    assert all(type(v) is ViewNodes for v in views.values())
    as_data = {cam: Data(**dict(v)) for cam, v in views.items()}  # user-built Data views
    a, b = AddBoxFeatures()(views), AddBoxFeatures()(as_data)
    for cam in views:
        assert torch.equal(a[cam].x_box, b[cam].x_box)
