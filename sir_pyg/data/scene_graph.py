"""The scene-graph schema and its one validation function.

A scene graph is a :class:`torch_geometric.data.Data` with

============== ================= ==========================================================
field          shape / type      meaning
============== ================= ==========================================================
``x``          ``[N, F]`` f32    node features: the selected modalities concatenated in
                                 :data:`MODALITY_ORDER` (see :func:`feature_layout`)
``edge_index`` ``[2, E]`` long   fully connected, no self loops (``E = N (N - 1)``)
``edge_attr``  ``[E, D]`` f32    edge features (distance, or constant 1)
``label``      ``[N]`` long      label class per node (vocabulary index)
``names``      list of N str     instance names
``relevant``   ``[N]`` bool      instruction-relevant nodes
``k``          ``[1]`` long      task-specific k (number of relevant nodes, at least 1)
``pos``        ``[N, 3]`` f32    3D centroids (only with the point-cloud modality)
``action``     ``[1, T, Da]``    action chunk (training windows only)
``goal``       ``[1, G]`` f32    language-goal embedding (added by the dataset)
============== ================= ==========================================================

Graph-level tensors carry a leading 1 so that a ``Batch`` gives ``[B, ...]``. No field
other than ``edge_index`` may contain ``"index"`` or ``"batch"`` (PyG's collate would offset
it). A Split-View sample is a ``dict`` of such graphs keyed by camera; a Fusion Graph is one.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor
from torch_geometric.data import Data

from sir_pyg import constants as c
from sir_pyg.nn.fully_connected import fully_connected_layout

#: Fixed order in which node modalities are concatenated into ``x``.
MODALITY_ORDER = ("label", "box", "crop", "points")
#: Box features per view: 4 corners (x, y) then the centre, normalised to [0, 1].
BOX_FEATURES = 10


class SceneGraphError(ValueError):
    """A scene graph that breaks the schema (the message names the field)."""


def _fail(where: str, msg: str) -> None:
    raise SceneGraphError(f"{where}: {msg}" if where else msg)


@functools.lru_cache(maxsize=128)
def _complete_edges(num_nodes: int) -> Tensor:
    idx = torch.arange(num_nodes)
    src = idx.repeat_interleave(num_nodes)
    dst = idx.repeat(num_nodes)
    keep = src != dst
    return torch.stack([src[keep], dst[keep]])


def fully_connected_edge_index(num_nodes: int) -> Tensor:
    """``[2, N (N - 1)]`` edges of the complete digraph without self loops, row-major (a
    fresh copy of a cached tensor)."""
    return _complete_edges(num_nodes).clone()


def set_fields(data: Data, fields: Mapping[str, Any]) -> Data:
    """``data[key] = value`` for every item of ``fields``, in order; returns ``data``.

    The result is what PyG's item assignment gives, at a fraction of its cost (the
    builders make two graphs per frame, so the bookkeeping adds up):
    item assignment first clears ``key`` from the storage's node/edge-attribute cache,
    and looking the cache up raises and catches an ``AttributeError`` on each call when
    there is none, as in a graph just made. So without a cache the values go straight
    into the storage's mapping; with one, or with a ``None`` value (which deletes the
    key), item by item as PyG does.
    """
    store = data._store
    if "_cached_attr" in store.__dict__ or any(v is None for v in fields.values()):
        for key, value in fields.items():
            data[key] = value
    else:
        store._mapping.update(fields)
    return data


def validate_scene_graph(data: Data, where: str = "") -> Data:
    """Check ``data`` against the schema above and return it unchanged.

    Raises:
        SceneGraphError: naming the field that breaks the schema.
    """
    if not isinstance(data, Data):
        _fail(where, f"expected a torch_geometric Data, got {type(data).__name__}")
    for key in data.keys():  # noqa: SIM118 (iterating a Data yields (key, value) pairs)
        if key != c.EDGE_INDEX and ("index" in key or "batch" in key):
            _fail(where, f"field {key!r} contains 'index'/'batch': PyG's collate would offset it")
    x = data.get(c.X)
    if not isinstance(x, Tensor) or x.dim() != 2 or x.dtype != torch.float32:
        _fail(where, f"`x` must be a float32 [N, F] tensor, got {_describe(x)}")
    n = x.size(0)
    if n == 0:
        _fail(where, "the scene graph has no node")
    if not torch.isfinite(x).all():
        _fail(where, "`x` has NaN or inf values")
    ei = data.get(c.EDGE_INDEX)
    if not isinstance(ei, Tensor) or ei.dtype != torch.long or ei.dim() != 2 or ei.size(0) != 2:
        _fail(where, f"`edge_index` must be a long [2, E] tensor, got {_describe(ei)}")
    if ei.size(1) != n * (n - 1) or fully_connected_layout(ei, n) is None:
        _fail(where, f"`edge_index` must be fully connected without self loops over {n} nodes")
    ea = data.get(c.EDGE_ATTR)
    if not isinstance(ea, Tensor) or ea.dtype != torch.float32 or ea.dim() != 2:
        _fail(where, f"`edge_attr` must be a float32 [E, D] tensor, got {_describe(ea)}")
    if ea.size(0) != ei.size(1):
        _fail(where, f"`edge_attr` has {ea.size(0)} rows for {ei.size(1)} edges")
    if not torch.isfinite(ea).all():
        _fail(where, "`edge_attr` has NaN or inf values")
    label = data.get(c.LABEL)
    if not isinstance(label, Tensor) or label.dtype != torch.long or label.shape != (n,):
        _fail(where, f"`label` must be a long [{n}] tensor, got {_describe(label)}")
    names = data.get(c.NAMES)
    if not isinstance(names, (list, tuple)) or len(names) != n:
        _fail(where, f"`names` must be a list of {n} instance names, got {_describe(names)}")
    if len(set(names)) != n:
        _fail(where, f"`names` has duplicates: {sorted(names)}")
    rel = data.get(c.RELEVANT)
    if not isinstance(rel, Tensor) or rel.dtype != torch.bool or rel.shape != (n,):
        _fail(where, f"`relevant` must be a bool [{n}] tensor, got {_describe(rel)}")
    k = data.get(c.K)
    if not isinstance(k, Tensor) or k.dtype != torch.long or k.shape != (1,):
        _fail(where, f"`k` must be a long [1] tensor, got {_describe(k)}")
    if not 1 <= int(k) <= n:
        _fail(where, f"`k` must be in [1, {n}], got {int(k)}")
    pos = data.get(c.POS)
    if pos is not None and (not isinstance(pos, Tensor) or pos.shape != (n, 3)):
        _fail(where, f"`pos` must be [{n}, 3], got {_describe(pos)}")
    for key in (c.ACTION, c.GOAL):
        value = data.get(key)
        if value is not None and (not isinstance(value, Tensor) or value.size(0) != 1):
            _fail(
                where,
                f"graph-level `{key}` must have a leading dimension 1, got {_describe(value)}",
            )
    return data


def _describe(value: object) -> str:
    if isinstance(value, Tensor):
        return f"{value.dtype} {list(value.shape)}"
    if value is None:
        return "nothing"
    if isinstance(value, (list, tuple)):
        return f"{type(value).__name__} of length {len(value)}"
    return type(value).__name__
