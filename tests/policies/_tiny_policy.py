"""A small SIR PolicyModule on the tiny demo file (label + box, hashing goals)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sir_pyg.data.datamodule import DemoDataModule
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.training import PolicyModule

LABELS = ("robot", "gripper", "table", "cube_0", "cube_1", "cube_2", "other")


def tiny_data(demo_file: Path, cache: Path, views: str = "split") -> DemoDataModule:
    sg = SceneGraphConfig(
        modalities=("label", "box"),
        views=views,
        labels=LABELS,
        other_label="other",
        min_pixels=4,
    )
    dm = DemoDataModule(
        str(demo_file),
        scene_graph=sg,
        text_encoder="hashing",
        batch_size=4,
        cache_dir=str(cache),
        proprio=True,
        progress=False,
    )
    dm.setup()
    return dm


def tiny_module(dm: DemoDataModule, **overrides: Any) -> PolicyModule:
    kwargs: dict[str, Any] = {
        "node_dim": dm.node_dim,
        "edge_dim": dm.edge_dim,
        "goal_dim": dm.goal_dim,
        "action_dim": dm.action_dim,
        "proprio_dim": dm.proprio_dim,
        "views": dm.views,
        "scene_graph": dm.scene_graph,
        "text_encoder": "hashing",
        "token_dim": 32,
        "graph": {"variant": "sir", "hidden_channels": 32, "scorer_hidden_channels": 16},
        "head_kwargs": {"width": 32, "encoder_layers": 1, "decoder_layers": 1, "heads": 2},
    }
    kwargs.update(overrides)
    module = PolicyModule(**kwargs)
    assert dm.action_stats is not None
    module.policy.normalizer.set_stats(**dm.action_stats.to_dict())
    return module
