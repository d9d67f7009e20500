"""Build a :class:`Policy` from plain settings (what configs and checkpoints hold)."""

from __future__ import annotations

from typing import Any

from sir_pyg import constants as c
from sir_pyg.policies.base import ActionHead, ObservationEncoder
from sir_pyg.policies.policy import Policy

OBSERVATIONS = ("graph", "image", "image_film", "pointcloud", "image_pointcloud")
HEADS = ("diffusion", "bc_transformer")


def _call(what: str, cls: type, *args: Any, **kwargs: Any) -> Any:
    try:
        return cls(*args, **kwargs)
    except TypeError as err:
        raise TypeError(f"{what} settings {sorted(kwargs)}: {err}") from err


def build_encoder(
    observation: str,
    node_dim: int,
    edge_dim: int,
    goal_dim: int,
    views: list[str],
    graph: dict[str, Any],
    encoder: dict[str, Any],
) -> ObservationEncoder:
    """The observation encoder named by ``observation`` (see :data:`OBSERVATIONS`)."""
    if observation == "graph":
        from sir_pyg.policies.graph_observation_encoder import GraphObservationEncoder

        if node_dim < 1:
            raise ValueError(
                f"graph policy: node_dim must be >= 1, got {node_dim} (link it from the data)"
            )
        variant = graph.get("variant", c.VARIANT_SIR)
        if variant not in c.VARIANTS:
            raise ValueError(f"model.graph.variant must be one of {c.VARIANTS}, got {variant!r}")
        return _call(
            "model.graph", GraphObservationEncoder, node_dim, goal_dim, views, edge_dim, **graph
        )
    if observation in ("image", "image_film"):
        from sir_pyg.policies.image_observation_encoder import ImageObservationEncoder

        kwargs = {
            "film": observation == "image_film",
            "goal_channels": goal_dim,
            "num_views": len(views),
            **encoder,
        }
        return _call("model.encoder", ImageObservationEncoder, **kwargs)
    if observation == "pointcloud":
        from sir_pyg.policies.point_cloud_observation_encoder import PointCloudObservationEncoder

        return _call("model.encoder", PointCloudObservationEncoder, **encoder)
    if observation == "image_pointcloud":
        from sir_pyg.policies.concat_observation_encoder import ConcatObservationEncoder
        from sir_pyg.policies.image_observation_encoder import ImageObservationEncoder
        from sir_pyg.policies.point_cloud_observation_encoder import PointCloudObservationEncoder

        image = _call(
            "model.encoder.image",
            ImageObservationEncoder,
            **{"goal_channels": goal_dim, "num_views": len(views), **encoder.get("image", {})},
        )
        points = _call(
            "model.encoder.points", PointCloudObservationEncoder, **encoder.get("points", {})
        )
        return ConcatObservationEncoder([image, points])
    raise ValueError(f"model.observation must be one of {OBSERVATIONS}, got {observation!r}")


def build_head(
    head: str, cond_channels: int, action_dim: int, chunk: int, kwargs: dict[str, Any]
) -> ActionHead:
    """The action head named by ``head`` (see :data:`HEADS`)."""
    if head == "diffusion":
        from sir_pyg.policies.diffusion_head import DiffusionHead

        return _call("model.head_kwargs", DiffusionHead, cond_channels, action_dim, chunk, **kwargs)
    if head == "bc_transformer":
        from sir_pyg.policies.bc_transformer_head import BCTransformerHead

        return _call(
            "model.head_kwargs", BCTransformerHead, cond_channels, action_dim, chunk, **kwargs
        )
    raise ValueError(f"model.head must be one of {HEADS}, got {head!r}")


def build_policy(
    observation: str,
    head: str,
    node_dim: int,
    edge_dim: int,
    goal_dim: int,
    action_dim: int,
    proprio_dim: int,
    views: list[str],
    chunk: int,
    token_dim: int,
    graph: dict[str, Any],
    encoder: dict[str, Any],
    head_kwargs: dict[str, Any],
    normalization: str,
    n_action_steps: int | None,
) -> Policy:
    """A policy from the settings of :class:`~sir_pyg.training.module.PolicyModule`."""
    enc = build_encoder(observation, node_dim, edge_dim, goal_dim, views, graph, encoder)
    act = build_head(head, token_dim, action_dim, chunk, head_kwargs)
    return Policy(
        enc,
        act,
        goal_dim=goal_dim,
        action_dim=action_dim,
        chunk=chunk,
        proprio_dim=proprio_dim,
        normalization=normalization,
        n_action_steps=n_action_steps,
    )
