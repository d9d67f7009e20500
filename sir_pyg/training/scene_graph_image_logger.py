"""Periodic TensorBoard figure of a validation scene graph with its kept nodes."""

from __future__ import annotations

import math
from typing import Any

import lightning as L
import numpy as np
from lightning.pytorch.callbacks import Callback

from sir_pyg import constants as c
from sir_pyg.policies.agent import subgraphs
from sir_pyg.policies.base import ViewSubgraph


def draw_subgraph(views: dict[str, ViewSubgraph], title: str = "") -> Any:
    """A matplotlib figure: per view, nodes on a circle, kept nodes filled with their
    weight, edges between kept nodes (the sub-graph the policy embeds)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, max(1, len(views)), figsize=(4.2 * max(1, len(views)), 4.2))
    axes = np.atleast_1d(axes)
    for ax, (view, sg) in zip(axes, views.items()):
        n = len(sg.names)
        angles = [2 * math.pi * i / max(n, 1) for i in range(n)]
        xy = np.array([[math.cos(a), math.sin(a)] for a in angles]).reshape(-1, 2)
        kept = [i for i in range(n) if sg.kept[i]]
        for a_i, i in enumerate(kept):
            for j in kept[a_i + 1 :]:
                ax.plot(*xy[[i, j]].T, color="tab:blue", alpha=0.35, lw=1.0, zorder=1)
        colors = ["tab:orange" if k else "lightgrey" for k in sg.kept]
        sizes = [200 + 600 * float(w) for w in sg.weight]
        ax.scatter(xy[:, 0], xy[:, 1], s=sizes, c=colors, edgecolors="black", zorder=2)
        for (x, y), name, s in zip(xy, sg.names, sg.score):
            ax.annotate(
                f"{name}\n{s:.2f}", (x * 1.22, y * 1.22), ha="center", va="center", fontsize=7
            )
        ax.set_title(f"{view}: {len(kept)}/{n} kept", fontsize=9)
        ax.set_xlim(-1.6, 1.6)
        ax.set_ylim(-1.6, 1.6)
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


class SceneGraphImageLogger(Callback):
    """Every ``every_n_epochs`` validation epochs, draws the first validation sample's scene
    graphs with the kept nodes highlighted (size = node weight, label = node score) and
    adds the figure to TensorBoard as ``val/scene_graph``.

    Args:
        every_n_epochs: period in epochs (0 disables it). (default: ``1``)
    """

    def __init__(self, every_n_epochs: int = 1) -> None:
        if every_n_epochs < 0:
            raise ValueError(f"every_n_epochs must be >= 0, got {every_n_epochs}")
        self.every_n_epochs = every_n_epochs
        self._batch: Any = None

    def on_validation_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        if batch_idx == 0:
            self._batch = batch

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        batch, self._batch = self._batch, None
        if (
            batch is None
            or not self.every_n_epochs
            or trainer.sanity_checking
            or trainer.current_epoch % self.every_n_epochs
            or not trainer.is_global_zero
        ):
            return
        experiment = getattr(trainer.logger, "experiment", None)
        if experiment is None or not hasattr(experiment, "add_figure"):
            return
        policy = getattr(pl_module, "policy", None)
        if policy is None:
            return
        _, enc = policy.encode(batch)
        views = subgraphs(enc, 0)
        if not views:
            return
        first = next(iter(enc.graphs.values()))
        step = int(first[c.STEP][0]) if c.STEP in first else -1
        fig = draw_subgraph(views, title=f"validation sample 0, step {step}")
        experiment.add_figure("val/scene_graph", fig, global_step=trainer.global_step)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(every_n_epochs={self.every_n_epochs})"
