"""Build a :class:`Policy` from its typed settings (:mod:`sir_pyg.policies.settings`)."""

from __future__ import annotations

from typing import Any, TypeVar

from sir_pyg.policies.base import ActionHead, ObservationEncoder
from sir_pyg.policies.policy import Policy
from sir_pyg.policies.settings import (
    HEADS,
    OBSERVATIONS,
    BCTransformerHeadSettings,
    DiffusionHeadSettings,
    GraphEncoderSettings,
    HeadSettings,
    ImageEncoderSettings,
    PointCloudEncoderSettings,
    _Settings,
)

__all__ = ["HEADS", "OBSERVATIONS", "build_encoder", "build_head", "build_policy"]

_S = TypeVar("_S", bound=_Settings)


def _typed(name: str, value: Any, cls: type[_S]) -> _S:
    """``value`` if it is ``cls`` settings, the defaults for ``None``."""
    if value is None:
        return cls()
    if not isinstance(value, cls):
        raise TypeError(
            f"`{name}` must be a {cls.__name__} or None, got {type(value).__name__} "
            f"(a dict converts with {cls.__name__}.from_dict)"
        )
    return value


def build_encoder(
    observation: str,
    node_dim: int,
    edge_dim: int,
    goal_dim: int,
    views: list[str],
    graph: GraphEncoderSettings | None = None,
    image: ImageEncoderSettings | None = None,
    pointcloud: PointCloudEncoderSettings | None = None,
) -> ObservationEncoder:
    """The observation encoder named by ``observation`` (see :data:`OBSERVATIONS`), with
    the settings it reads (``None``: the defaults; the others are ignored).

    Raises:
        ValueError: an unknown observation, or a graph policy without node features.
        TypeError: settings of the wrong class.
    """
    if observation == "graph":
        from sir_pyg.policies.graph_observation_encoder import GraphObservationEncoder

        if node_dim < 1:
            raise ValueError(
                f"graph policy: node_dim must be >= 1, got {node_dim} (link it from the data)"
            )
        kwargs = _typed("graph", graph, GraphEncoderSettings).to_dict()
        shared = kwargs.pop("shared")
        return GraphObservationEncoder(node_dim, goal_dim, views, edge_dim, shared=shared, **kwargs)
    if observation not in OBSERVATIONS:
        raise ValueError(f"model.observation must be one of {OBSERVATIONS}, got {observation!r}")
    from sir_pyg.policies.image_observation_encoder import ImageObservationEncoder
    from sir_pyg.policies.point_cloud_observation_encoder import PointCloudObservationEncoder

    def image_encoder(film: bool) -> ImageObservationEncoder:
        s = _typed("image", image, ImageEncoderSettings)
        return ImageObservationEncoder(
            out_channels=s.out_channels,
            num_views=len(views),
            film=film,
            goal_channels=goal_dim,
            weights=s.weights,
            backbone=s.backbone,
            pretrained=s.pretrained,
            resize=s.resize,
        )

    def points_encoder() -> PointCloudObservationEncoder:
        s = _typed("pointcloud", pointcloud, PointCloudEncoderSettings)
        return PointCloudObservationEncoder(**s.to_dict())

    if observation in ("image", "image_film"):
        return image_encoder(film=observation == "image_film")
    if observation == "pointcloud":
        return points_encoder()
    from sir_pyg.policies.concat_observation_encoder import ConcatObservationEncoder

    return ConcatObservationEncoder([image_encoder(film=False), points_encoder()])


def build_head(
    head: str,
    cond_channels: int,
    action_dim: int,
    chunk: int,
    settings: HeadSettings | None = None,
) -> ActionHead:
    """The action head named by ``head`` (see :data:`HEADS`) with its settings
    (``None``: the defaults).

    Raises:
        ValueError: an unknown head.
        TypeError: settings of another head.
    """
    if head == "diffusion":
        from sir_pyg.policies.diffusion_head import DiffusionHead

        d = _typed("diffusion", settings, DiffusionHeadSettings)
        return DiffusionHead(cond_channels, action_dim, chunk, **d.to_dict())
    if head == "bc_transformer":
        from sir_pyg.policies.bc_transformer_head import BCTransformerHead

        b = _typed("bc_transformer", settings, BCTransformerHeadSettings)
        return BCTransformerHead(cond_channels, action_dim, chunk, **b.to_dict())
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
    graph: GraphEncoderSettings | None = None,
    image: ImageEncoderSettings | None = None,
    pointcloud: PointCloudEncoderSettings | None = None,
    diffusion: DiffusionHeadSettings | None = None,
    bc_transformer: BCTransformerHeadSettings | None = None,
    normalization: str = "minmax",
    n_action_steps: int | None = None,
) -> Policy:
    """A policy from the settings of :class:`~sir_pyg.training.module.PolicyModule`.

    Args:
        observation (str): See :data:`OBSERVATIONS`.
        head (str): See :data:`HEADS`.
        node_dim / edge_dim / goal_dim / action_dim / proprio_dim (int): The data's sizes.
        views (list[str]): View names in token order.
        chunk (int): Actions per chunk.
        token_dim (int): Width of the condition tokens.
        graph / image / pointcloud (optional): The encoders' settings; the observation's
            are read, ``None`` gives the defaults. (default: ``None``)
        diffusion / bc_transformer (optional): The heads' settings; ``head``'s are read.
            (default: ``None``)
        normalization (str, optional): Action normalisation. (default: ``"minmax"``)
        n_action_steps (int, optional): Actions executed per chunk. (default: ``chunk``)
    """
    enc = build_encoder(observation, node_dim, edge_dim, goal_dim, views, graph, image, pointcloud)
    act = build_head(
        head, token_dim, action_dim, chunk, diffusion if head == "diffusion" else bc_transformer
    )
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
