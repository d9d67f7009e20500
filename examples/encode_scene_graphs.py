"""Encode a batch of scene graphs with SIR and read the explanation (the kept sub-graph).

python examples/encode_scene_graphs.py
"""

from __future__ import annotations

import torch
from torch_geometric.data import Batch, Data

from sir_pyg.nn import SceneGraphEncoder


def scene_graph(names: list[str], relevant: set[str], goal: torch.Tensor) -> Data:
    n = len(names)
    idx = torch.arange(n)
    edge_index = torch.cartesian_prod(idx, idx).t()
    edge_index = edge_index[:, edge_index[0] != edge_index[1]]
    pos = torch.rand(n, 2)
    distance = (pos[edge_index[0]] - pos[edge_index[1]]).norm(dim=-1, keepdim=True)
    rel = torch.tensor([name in relevant for name in names])
    return Data(
        x=torch.randn(n, 32),
        edge_index=edge_index,
        edge_attr=distance,
        names=names,
        relevant=rel,
        k=torch.tensor([int(rel.sum())]),
        goal=goal.view(1, -1),
    )


def main() -> None:
    torch.manual_seed(0)
    goal = torch.randn(384)  # e.g. a sentence embedding of "lift the red cube"
    scenes = [
        scene_graph(
            ["robot", "gripper", "red_cube", "bowl", "table"],
            {"robot", "gripper", "red_cube"},
            goal,
        ),
        scene_graph(
            ["robot", "gripper", "red_cube", "green_can", "bin", "table", "plate"],
            {"robot", "gripper", "red_cube"},
            goal,
        ),
    ]
    batch = Batch.from_data_list(scenes)
    encoder = SceneGraphEncoder(
        in_channels=32, goal_channels=384, hidden_channels=64, variant="sir", edge_dim=1
    )
    out = encoder.forward_data(batch)
    print(encoder)
    print(
        "embedding",
        tuple(out.embedding.shape),
        "aux losses",
        {k: round(v.item(), 4) for k, v in out.losses.items()},
    )
    mask = out.node_mask
    names = [name for graph in batch.names for name in graph]
    for g in range(batch.num_graphs):
        kept = [
            f"{names[i]} ({mask.score[i]:.2f})"
            for i in range(batch.num_nodes)
            if mask.batch[i] == g and mask.mask[i]
        ]
        print(f"graph {g}: keeps {int(mask.k[g])} nodes: {', '.join(kept)}")


if __name__ == "__main__":
    main()
