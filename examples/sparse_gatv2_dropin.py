"""SparseGATv2 as a drop-in for PyG's GATv2Conv, and what edge weights guarantee.

python examples/sparse_gatv2_dropin.py
"""

from __future__ import annotations

import torch
from torch_geometric.data import Batch, Data
from torch_geometric.nn import GATv2Conv

from sir_pyg.nn import SparseGATv2


def complete_graph(num_nodes: int) -> torch.Tensor:
    idx = torch.arange(num_nodes)
    edge_index = torch.cartesian_prod(idx, idx).t()
    return edge_index[:, edge_index[0] != edge_index[1]]


def main() -> None:
    torch.manual_seed(0)
    graphs = [
        Data(
            x=torch.randn(n, 16), edge_index=complete_graph(n), edge_attr=torch.rand(n * (n - 1), 1)
        )
        for n in (4, 7, 12)
    ]
    batch = Batch.from_data_list(graphs)

    # 1. Same constructor, same parameters: load a GATv2Conv checkpoint as is.
    pyg = GATv2Conv(16, 32, heads=4, edge_dim=1)
    ours = SparseGATv2(16, 32, heads=4, edge_dim=1)
    ours.load_state_dict(pyg.state_dict())
    diff = ours(batch.x, batch.edge_index, batch.edge_attr) - pyg(
        batch.x, batch.edge_index, batch.edge_attr
    )
    print(f"max |SparseGATv2 - GATv2Conv| = {diff.abs().max():.2e}  (path: {ours.last_path})")

    # 2. Edge weights NW(u)·NW(v): a node of weight 0 cannot influence any other node.
    node_weight = torch.rand(batch.num_nodes)
    removed = torch.rand(batch.num_nodes) < 0.4
    node_weight[removed] = 0.0
    edge_weight = node_weight[batch.edge_index[0]] * node_weight[batch.edge_index[1]]
    out = ours(batch.x, batch.edge_index, batch.edge_attr, edge_weight=edge_weight)
    x2 = batch.x.clone()
    x2[removed] += 1000.0 * torch.randn_like(x2[removed])
    out2 = ours(x2, batch.edge_index, batch.edge_attr, edge_weight=edge_weight)
    change = (out2 - out)[~removed].abs().max()
    print(f"{int(removed.sum())} nodes removed; others change by {change:.1e}")


if __name__ == "__main__":
    main()
