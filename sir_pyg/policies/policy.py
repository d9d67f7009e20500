"""The policy: observation encoder + condition tokens + action head, with LeRobot's API."""

from __future__ import annotations

from collections import deque
from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.data import Batch

from sir_pyg import constants as c
from sir_pyg.policies.base import ActionHead, ObsBatch, ObservationEncoder, ObservationEncoding
from sir_pyg.policies.normalizer import ActionNormalizer


def reference_view(obs: ObsBatch) -> Batch:
    """The batch that carries the graph-level fields (``goal``, ``action``, ...): the first
    view of a Split-View dict, else the batch itself."""
    if isinstance(obs, dict):
        if not obs:
            raise ValueError("the observation batch is an empty dict (no view)")
        return next(iter(obs.values()))
    return obs


class Policy(nn.Module):
    r"""A language-conditioned visuomotor policy in LeRobot's shape.

    The condition tokens of the action head are

    .. math::
        [\,W_g\,\mathbf{g},\; W_z\,\mathbf{z}_1, \dots, W_z\,\mathbf{z}_S,\;
        W_p\,\mathbf{p}\,]

    — the goal embedding, the observation encoder's tokens (one per view embedding, or one
    per point-cloud patch) and, when ``proprio_dim > 0``, the proprioception. The loss is
    the head's action loss on normalised actions plus the encoder's auxiliary loss (for
    SIR: 0.1 · soft histogram + instruction L1).

    API (LeRobot): :meth:`forward` ``(batch) -> (loss, info)`` never mutates the batch;
    :meth:`predict_action_chunk` ``(obs) -> [B, T, Da]``; :meth:`select_action` pops one
    action per call from a queue refilled with ``n_action_steps`` actions of a new chunk
    (open-loop chunk execution, as in the paper); :meth:`reset` clears the queue.

    Args:
        encoder (ObservationEncoder): Observation encoder.
        head (ActionHead): Action head; its ``cond_channels`` is the token width.
        goal_dim (int): Goal (language) embedding size.
        action_dim (int): Action size ``Da``.
        chunk (int, optional): Actions per chunk ``T``. (default: ``10``)
        proprio_dim (int, optional): Proprioception size (0: not used). (default: ``0``)
        normalization (str, optional): :class:`ActionNormalizer` mode. (default: ``"minmax"``)
        n_action_steps (int, optional): Actions of each chunk executed before replanning.
            (default: ``chunk``)
    """

    def __init__(
        self,
        encoder: ObservationEncoder,
        head: ActionHead,
        goal_dim: int,
        action_dim: int,
        chunk: int = c.ACTION_CHUNK,
        proprio_dim: int = 0,
        normalization: str = "minmax",
        n_action_steps: int | None = None,
    ) -> None:
        super().__init__()
        if head.action_dim != action_dim or head.chunk != chunk:
            raise ValueError(
                f"the head predicts [{head.chunk}, {head.action_dim}] chunks, the policy "
                f"[{chunk}, {action_dim}]"
            )
        self.encoder = encoder
        self.head = head
        self.goal_dim = goal_dim
        self.action_dim = action_dim
        self.chunk = chunk
        self.proprio_dim = proprio_dim
        self.n_action_steps = chunk if n_action_steps is None else n_action_steps
        if not 1 <= self.n_action_steps <= chunk:
            raise ValueError(f"n_action_steps must be in 1..{chunk}, got {n_action_steps}")
        width = head.cond_channels
        self.goal_token = nn.Linear(goal_dim, width)
        self.obs_token: nn.Module = (
            nn.Linear(encoder.out_channels, width)
            if encoder.out_channels != width
            else nn.Identity()
        )
        self.proprio_token = nn.Linear(proprio_dim, width) if proprio_dim > 0 else None
        self.normalizer = ActionNormalizer(action_dim, normalization)
        self._queue: deque[Tensor] = deque()

    # ------------------------------------------------------------------------------------
    def _inputs(self, obs: ObsBatch) -> tuple[Tensor, Tensor | None]:
        ref = reference_view(obs)
        goal = ref.get(c.GOAL)
        if goal is None:
            raise ValueError("the batch has no `goal` field ([B, G] instruction embedding)")
        if goal.dim() != 2 or goal.size(-1) != self.goal_dim:
            raise ValueError(
                f"`goal` must be [B, {self.goal_dim}] (the policy's goal_dim), got "
                f"{tuple(goal.shape)}: is the data's text encoder the model's?"
            )
        proprio = None
        if self.proprio_dim > 0:
            proprio = ref.get(c.PROPRIO)
            if proprio is None:
                raise ValueError(
                    f"the policy uses proprioception ({self.proprio_dim}) but the batch has no "
                    f"`{c.PROPRIO}` field"
                )
            if proprio.shape != (goal.size(0), self.proprio_dim):
                raise ValueError(
                    f"`{c.PROPRIO}` must be [B, {self.proprio_dim}], got {tuple(proprio.shape)}"
                )
        return goal, proprio

    def encode(self, obs: ObsBatch, losses: bool = True) -> tuple[Tensor, ObservationEncoding]:
        """Condition tokens ``[B, S, D]`` and the encoder's output (node masks and, with
        ``losses``, the auxiliary losses)."""
        goal, proprio = self._inputs(obs)
        enc = self.encoder(obs, goal, losses)
        parts = [self.goal_token(goal)[:, None], self.obs_token(enc.tokens)]
        if self.proprio_token is not None and proprio is not None:
            parts.append(self.proprio_token(proprio)[:, None])
        return torch.cat(parts, dim=1), enc

    def forward(self, batch: ObsBatch) -> tuple[Tensor, dict[str, Any]]:
        """Training loss and an info dict (``loss/*`` scalars, ``encoding``)."""
        ref = reference_view(batch)
        actions = ref.get(c.ACTION)
        mask = ref.get(c.ACTION_MASK)
        if actions is None:
            raise ValueError("the batch has no `action` field ([B, T, Da] action chunks)")
        if actions.dim() != 3 or actions.shape[1:] != (self.chunk, self.action_dim):
            raise ValueError(
                f"`action` must be [B, {self.chunk}, {self.action_dim}] (the policy's chunk and "
                f"action_dim), got {tuple(actions.shape)}"
            )
        if mask is None:
            mask = torch.ones(actions.shape[:2], dtype=torch.bool, device=actions.device)
        cond, enc = self.encode(batch)
        action_loss = self.head.loss(cond, self.normalizer.normalize(actions), mask.bool())
        loss = action_loss + enc.aux_loss
        info: dict[str, Any] = {
            "loss/action": action_loss.detach(),
            "loss/aux": enc.aux_loss.detach(),
            **{f"loss/{k}": v.detach() for k, v in enc.losses.items()},
            "encoding": enc,
        }
        return loss, info

    @torch.no_grad()
    def predict_action_chunk(
        self, obs: ObsBatch, generator: torch.Generator | None = None
    ) -> Tensor:
        """``[B, T, Da]`` actions (unnormalised) for a batch of observations."""
        return self.plan(obs, generator)[0]

    @torch.no_grad()
    def plan(
        self, obs: ObsBatch, generator: torch.Generator | None = None
    ) -> tuple[Tensor, ObservationEncoding]:
        """Like :meth:`predict_action_chunk`, also returning the encoding (node masks)."""
        cond, enc = self.encode(obs, losses=False)  # inference: no auxiliary losses
        actions = self.normalizer.unnormalize(self.head.sample(cond, generator=generator))
        return actions, enc

    @torch.no_grad()
    def select_action(self, obs: ObsBatch, generator: torch.Generator | None = None) -> Tensor:
        """The next ``[B, Da]`` action; a new chunk is predicted when the queue is empty."""
        if not self._queue:
            chunk = self.predict_action_chunk(obs, generator)
            self._queue.extend(chunk[:, : self.n_action_steps].transpose(0, 1))
        return self._queue.popleft()

    def reset(self) -> None:
        """Forget queued actions (call at the start of each episode)."""
        self._queue.clear()

    def compile_for_inference(self, **options: Any) -> bool:
        """Compile for inference what supports it: the action head's sampler
        (:meth:`DiffusionHead.compile_sampler`) and the scene-graph encoders
        (:meth:`GraphObservationEncoder.compile_for_inference`); returns whether anything
        is compiled. Training is not affected."""
        compiled = False
        compile_sampler = getattr(self.head, "compile_sampler", None)
        if compile_sampler is not None:
            compile_sampler(**options)
            compiled = True
        compile_encoder = getattr(self.encoder, "compile_for_inference", None)
        if compile_encoder is not None:
            compiled = bool(compile_encoder(**options)) or compiled
        return compiled

    def extra_repr(self) -> str:
        return (
            f"goal_dim={self.goal_dim}, action_dim={self.action_dim}, chunk={self.chunk}, "
            f"proprio_dim={self.proprio_dim}, n_action_steps={self.n_action_steps}"
        )
