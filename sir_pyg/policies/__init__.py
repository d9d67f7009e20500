"""Policies: observation encoders, action heads and the LeRobot-style :class:`Policy`."""

from sir_pyg.policies.agent import PolicyAgent
from sir_pyg.policies.base import (
    ActionHead,
    ObservationEncoder,
    ObservationEncoding,
    PlanRecord,
    RolloutAgent,
    ViewSubgraph,
)
from sir_pyg.policies.builders import HEADS, OBSERVATIONS, build_policy
from sir_pyg.policies.diffusion_head import DiffusionHead
from sir_pyg.policies.graph_observation_encoder import GraphObservationEncoder
from sir_pyg.policies.normalizer import ActionNormalizer
from sir_pyg.policies.policy import Policy

__all__ = [
    "HEADS",
    "OBSERVATIONS",
    "ActionHead",
    "ActionNormalizer",
    "DiffusionHead",
    "GraphObservationEncoder",
    "ObservationEncoder",
    "ObservationEncoding",
    "PlanRecord",
    "Policy",
    "PolicyAgent",
    "RolloutAgent",
    "ViewSubgraph",
    "build_policy",
]
