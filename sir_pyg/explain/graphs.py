"""Explanation graphs (paper eq. 3): how often each node and edge is kept in the sub-graph.

For a set of scene graphs (each view graph at each plan step is one scene graph),

    p_{p,n} = (number of sub-graphs n is in) / (number of scene graphs n is in),

for nodes n and for edges n = {u, v}. A view graph is fully connected, so its edges are
the unordered pairs of its nodes, and a sub-graph's edges are the pairs of kept nodes:
an edge is *present* in a scene graph when both end nodes are, and *kept* when both are
kept. Nodes are identified by instance name; the same name in two views of a Split-View
policy is the same node of the explanation graph (pass ``view=`` to build one view's graph).

* rollout-explanation graph: the scene graphs of one episode (all plans, all views);
* task-explanation graph: the scene graphs of all episodes of one task for one model.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sir_pyg.explain.records import EpisodeRecord, ViewGraph, iter_scene_graphs

__all__ = [
    "ExplanationGraph",
    "explanation_graph",
    "rollout_explanation",
    "task_explanation",
]


@dataclass(frozen=True)
class ExplanationGraph:
    """Keep counts of nodes and edges over a set of scene graphs.

    Attributes:
        nodes: node names, sorted.
        node_present: ``[V]`` number of scene graphs containing each node.
        node_kept: ``[V]`` number of sub-graphs containing each node.
        edge_present: ``[V, V]`` symmetric, number of scene graphs containing both nodes
            (diagonal unused, 0).
        edge_kept: ``[V, V]`` symmetric, number of sub-graphs containing both nodes.
        num_scene_graphs: how many scene graphs were counted.
    """

    nodes: tuple[str, ...]
    node_present: np.ndarray
    node_kept: np.ndarray
    edge_present: np.ndarray
    edge_kept: np.ndarray
    num_scene_graphs: int

    @property
    def node_p(self) -> dict[str, float]:
        """Node → p (every node that occurred in at least one scene graph)."""
        return {n: float(k / p) for n, k, p in zip(self.nodes, self.node_kept, self.node_present)}

    @property
    def edge_p(self) -> dict[tuple[str, str], float]:
        """``(u, v)`` with ``u < v`` → p, for every pair that occurred together."""
        out: dict[tuple[str, str], float] = {}
        iu, iv = np.nonzero(np.triu(self.edge_present, k=1))
        for i, j in zip(iu.tolist(), iv.tolist()):
            out[(self.nodes[i], self.nodes[j])] = float(
                self.edge_kept[i, j] / self.edge_present[i, j]
            )
        return out

    def p_node(self, name: str) -> float:
        """p of one node.

        Raises:
            KeyError: if the node never occurred.
        """
        i = self._index(name)
        return float(self.node_kept[i] / self.node_present[i])

    def p_edge(self, u: str, v: str) -> float:
        """p of the edge ``{u, v}`` (order does not matter).

        Raises:
            KeyError: if the two nodes never occurred in one scene graph, or ``u == v``.
        """
        if u == v:
            raise KeyError(f"no self edges in an explanation graph: {u!r}")
        i, j = self._index(u), self._index(v)
        if self.edge_present[i, j] == 0:
            raise KeyError(f"nodes {u!r} and {v!r} never occurred in one scene graph")
        return float(self.edge_kept[i, j] / self.edge_present[i, j])

    def _index(self, name: str) -> int:
        try:
            return self.nodes.index(name)
        except ValueError:
            raise KeyError(f"node {name!r} is not in the explanation graph {self.nodes}") from None

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form: nodes and edges with p and counts."""
        nodes = [
            {"name": n, "p": float(k / p), "kept": int(k), "present": int(p)}
            for n, k, p in zip(self.nodes, self.node_kept, self.node_present)
        ]
        edges = []
        for (u, v), p in self.edge_p.items():
            i, j = self.nodes.index(u), self.nodes.index(v)
            edges.append(
                {
                    "u": u,
                    "v": v,
                    "p": p,
                    "kept": int(self.edge_kept[i, j]),
                    "present": int(self.edge_present[i, j]),
                }
            )
        return {"num_scene_graphs": self.num_scene_graphs, "nodes": nodes, "edges": edges}

    def __len__(self) -> int:
        return len(self.nodes)

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(nodes={len(self.nodes)}, "
            f"scene_graphs={self.num_scene_graphs})"
        )


def explanation_graph(graphs: Iterable[ViewGraph]) -> ExplanationGraph:
    """Count eq. 3 over scene graphs.

    Args:
        graphs: the scene graphs (each with its ``kept`` flags).

    Returns:
        The :class:`ExplanationGraph` (empty if no graph was given).
    """
    graphs = list(graphs)
    names = sorted({n for g in graphs for n in g.names})
    index = {n: i for i, n in enumerate(names)}
    present = np.zeros((len(graphs), len(names)), dtype=np.int64)
    kept = np.zeros_like(present)
    for r, g in enumerate(graphs):
        cols = [index[n] for n in g.names]
        present[r, cols] = 1
        kept[r, cols] = np.asarray(g.kept, dtype=np.int64)
    edge_present = present.T @ present
    edge_kept = kept.T @ kept
    np.fill_diagonal(edge_present, 0)
    np.fill_diagonal(edge_kept, 0)
    return ExplanationGraph(
        nodes=tuple(names),
        node_present=present.sum(0),
        node_kept=kept.sum(0),
        edge_present=edge_present,
        edge_kept=edge_kept,
        num_scene_graphs=len(graphs),
    )


def rollout_explanation(record: EpisodeRecord, view: str | None = None) -> ExplanationGraph:
    """Rollout-explanation graph: every view graph of every plan step of one episode.

    Args:
        record: the episode.
        view: only this view's graphs (default: ``None``, all views pooled by node name).
    """
    return explanation_graph(g for _, _, g in iter_scene_graphs(record, view))


def task_explanation(
    records: Iterable[EpisodeRecord],
    task: str,
    model: str,
    view: str | None = None,
    distractors: int | None = None,
    train_seed: int | str | None = "all",
) -> ExplanationGraph:
    """Task-explanation graph: every scene graph of every episode of ``task`` by ``model``.

    Args:
        records: episode records (others are filtered out).
        task: the task.
        model: the model.
        view: only this view (default: ``None``, all views).
        distractors: only episodes with this distractor count (default: ``None``, all).
        train_seed: only this training seed (default: ``"all"``, every seed; ``None``
            selects records whose seed is null).
    """
    graphs = [
        g
        for r in records
        if r.task == task
        and r.model == model
        and (distractors is None or r.distractors == distractors)
        and (train_seed == "all" or r.train_seed == train_seed)
        for _, _, g in iter_scene_graphs(r, view)
    ]
    return explanation_graph(graphs)
