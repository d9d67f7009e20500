"""Interfaces shared by the policy parts: observation encoders, action heads, rollout agents.

The policy (:class:`~sir_pyg.policies.policy.Policy`) composes one
:class:`ObservationEncoder` (scene graph, image, point cloud) and one :class:`ActionHead`
(diffusion, BC-Transformer). Everything between them is a sequence of condition tokens
``[B, S, D]``: the goal token first, then the encoder's tokens (one per view embedding, or
one per point-cloud patch), then an optional proprioception token.

A batch is what PyG's ``DataLoader`` makes of the samples of
:mod:`sir_pyg.data.window_dataset`: a ``dict`` view → ``Batch`` (Split-View) or one
``Batch`` (Fusion Graph, image, point cloud). Graph-level fields (``action [B, T, Da]``,
``action_mask [B, T]``, ``goal [B, G]``, ``proprio [B, P]``) are equal on every view.

Rollout records (:class:`PlanRecord`) carry the per-replanning sub-graph the explainer reads;
their JSON layout is documented in ``docs/architecture.md``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeAlias, runtime_checkable

import numpy as np
from torch import Tensor, nn
from torch_geometric.data import Batch

from sir_pyg.data.observation import Observation
from sir_pyg.nn.node_mask import NodeMask

#: A collated training/inference batch (see the module docstring).
ObsBatch: TypeAlias = "dict[str, Batch] | Batch"


@dataclass
class ObservationEncoding:
    """What an observation encoder hands to the action head.

    Attributes:
        tokens: ``[B, S, D]`` condition tokens (``D`` = the encoder's ``out_channels``).
        aux_loss: 0-d weighted auxiliary loss to add to the action loss (0 if none).
        losses: unweighted auxiliary losses by name, for logging.
        node_masks: view → :class:`NodeMask` (graph encoders only; empty otherwise).
        graphs: view → the ``Batch`` the masks refer to (names, relevant, ...).
    """

    tokens: Tensor
    aux_loss: Tensor
    losses: dict[str, Tensor] = field(default_factory=dict)
    node_masks: dict[str, NodeMask] = field(default_factory=dict)
    graphs: dict[str, Batch] = field(default_factory=dict)


class ObservationEncoder(nn.Module, abc.ABC):
    """Base class: ``forward(obs, goal, losses=True) -> ObservationEncoding``.

    ``losses=False`` (inference) lets an encoder skip its auxiliary losses: the
    encoding's ``losses`` may then be empty and ``aux_loss`` 0.

    Subclasses set :attr:`out_channels` (token width) and :attr:`num_tokens` (``S``
    without goal/proprio tokens) in ``__init__``.
    """

    out_channels: int
    num_tokens: int

    @abc.abstractmethod
    def forward(self, obs: ObsBatch, goal: Tensor, losses: bool = True) -> ObservationEncoding:
        """Encode a batch of observations given the goals ``[B, G]``."""


class ActionHead(nn.Module, abc.ABC):
    """Base class of action generators over condition tokens.

    ``loss(cond [B, S, D], actions [B, T, Da], mask [B, T] bool) -> 0-d Tensor`` on
    *normalised* actions (padding steps, ``mask == False``, excluded);
    ``sample(cond [B, S, D], generator=None) -> [B, T, Da]`` normalised actions.
    Subclasses take ``cond_channels``, ``action_dim`` and ``chunk`` as their first arguments.
    """

    cond_channels: int
    action_dim: int
    chunk: int

    @abc.abstractmethod
    def loss(self, cond: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        """The training loss on normalised actions (padding excluded)."""

    @abc.abstractmethod
    def sample(self, cond: Tensor, generator: Any | None = None) -> Tensor:
        """Normalised action chunks ``[B, T, Da]``."""

    def sample_with_grad(self, cond: Tensor, generator: Any | None = None) -> Tensor:
        """:meth:`sample` with autograd enabled, drawing the same random numbers from the
        same ``generator`` state (gradient attributions replay a plan with it).

        Raises:
            NotImplementedError: the head has no differentiable sampler.
        """
        raise NotImplementedError(f"{type(self).__name__} has no differentiable sampler")


@dataclass
class ViewSubgraph:
    """One view's scene graph at a replanning step, with the kept sub-graph.

    Attributes:
        names: instance names of all nodes of the scene graph (in node order).
        kept: per node, whether it is in the sub-graph.
        score: per node, the node score NS in [0, 1].
        weight: per node, the node weight NW (0 for removed nodes).
    """

    names: list[str]
    kept: list[bool]
    score: list[float]
    weight: list[float]

    def to_json(self) -> dict[str, Any]:
        return {"names": self.names, "kept": self.kept, "score": self.score, "weight": self.weight}


@dataclass
class PlanRecord:
    """One replanning step of a rollout: the control step and the per-view sub-graphs."""

    step: int
    views: dict[str, ViewSubgraph] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"step": self.step, "views": {v: s.to_json() for v, s in self.views.items()}}


@runtime_checkable
class RolloutAgent(Protocol):
    """What the rollout runner drives (no Lightning, no torch types in the interface).

    ``reset()`` before each episode; ``plan(obs)`` returns the next action chunk
    ``[T, Da]`` float (executed open loop) and the views' sub-graphs (empty for policies
    without graphs). An agent may also set ``last_grad_cam`` (camera → ``{"share",
    "relevant_area"}``, see :class:`~sir_pyg.policies.agent.PolicyAgent`) during ``plan``;
    the runner records it with the plan when it is not ``None``.
    """

    def reset(self) -> None: ...

    def plan(self, obs: Observation) -> tuple[np.ndarray, dict[str, ViewSubgraph]]: ...
