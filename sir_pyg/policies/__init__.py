"""Policies: observation encoders, action heads, their typed settings and the LeRobot-style
:class:`Policy`."""

from sir_pyg.policies.agent import PolicyAgent
from sir_pyg.policies.base import (
    ActionHead,
    ObservationEncoder,
    ObservationEncoding,
    PlanRecord,
    RolloutAgent,
    ViewSubgraph,
)
from sir_pyg.policies.bc_transformer_head import BCTransformerHead
from sir_pyg.policies.builders import HEADS, OBSERVATIONS, build_policy
from sir_pyg.policies.concat_observation_encoder import ConcatObservationEncoder
from sir_pyg.policies.diffusion_head import DiffusionHead
from sir_pyg.policies.graph_observation_encoder import GraphObservationEncoder
from sir_pyg.policies.image_observation_encoder import ImageObservationEncoder
from sir_pyg.policies.normalizer import ActionNormalizer
from sir_pyg.policies.point_cloud_observation_encoder import PointCloudObservationEncoder
from sir_pyg.policies.policy import Policy
from sir_pyg.policies.settings import (
    BCTransformerHeadSettings,
    DiffusionHeadSettings,
    GraphEncoderSettings,
    ImageEncoderSettings,
    PointCloudEncoderSettings,
    resolve_settings,
)

__all__ = [
    "HEADS",
    "OBSERVATIONS",
    "ActionHead",
    "ActionNormalizer",
    "BCTransformerHead",
    "BCTransformerHeadSettings",
    "ConcatObservationEncoder",
    "DiffusionHead",
    "DiffusionHeadSettings",
    "GraphEncoderSettings",
    "GraphObservationEncoder",
    "ImageEncoderSettings",
    "ImageObservationEncoder",
    "ObservationEncoder",
    "ObservationEncoding",
    "PlanRecord",
    "PointCloudEncoderSettings",
    "PointCloudObservationEncoder",
    "Policy",
    "PolicyAgent",
    "RolloutAgent",
    "ViewSubgraph",
    "build_policy",
    "resolve_settings",
]
