"""Grad-CAM of the image baselines: how much of a plan's pixel attribution lies on the
instruction-relevant objects.

The paper argues that SIR's kept sub-graph explains a plan more consistently than pixel
attributions of an image policy. To put the two side by side, each plan of an image
baseline gets, per camera, a Grad-CAM map (Selvaraju et al., 2017) on the last stage of
its ResNet (the ResNet18, or the ResNet8 crop encoder of ``backbone="crop_encoder"``),
computed with captum (:class:`captum.attr.LayerGradCam`, upsampled with
:meth:`captum.attr.LayerAttribution.interpolate`), and the share of the map's mass on the
relevant objects' pixels is recorded beside those pixels' area fraction, the share a
uniform map would get (:func:`relevant_mass`). The records side is
:func:`sir_pyg.explain.metrics.grad_cam_metrics`.

captum is an optional dependency (the ``suite`` extra); it is imported when a map is
computed.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from torch_geometric.data.data import BaseData

from sir_pyg import constants as c
from sir_pyg.policies.base import ObsBatch
from sir_pyg.policies.concat_observation_encoder import ConcatObservationEncoder
from sir_pyg.policies.image_observation_encoder import ImageObservationEncoder
from sir_pyg.policies.policy import Policy

__all__ = ["GradCam", "GradCamShare", "grad_cam", "image_encoder_of", "relevant_mass"]

#: Decimals kept in the records (like the sub-graphs' scores).
DECIMALS = 6


@dataclass(frozen=True)
class GradCamShare:
    """One camera's Grad-CAM summary at one plan step.

    Attributes:
        share: :math:`\\sum_p M_p R_p / \\sum_p M_p` in :math:`[0, 1]`, the fraction of
            the map's mass :math:`M` on the relevant pixels :math:`R`; ``None`` when the
            map is zero everywhere (no pixel raises the target), where the fraction is
            undefined.
        relevant_area: :math:`\\frac{1}{HW} \\sum_p R_p`, the share a uniform map gets (the
            chance level of :attr:`share`).
    """

    share: float | None
    relevant_area: float

    def to_json(self) -> dict[str, float | None]:
        """``{"share": float | None, "relevant_area": float}``, rounded for the records."""
        share = None if self.share is None else round(self.share, DECIMALS)
        return {
            c.REC_GRAD_CAM_SHARE: share,
            c.REC_GRAD_CAM_RELEVANT_AREA: round(self.relevant_area, DECIMALS),
        }


@dataclass(frozen=True)
class GradCam:
    """The Grad-CAM maps of one plan, one per camera view.

    Attributes:
        maps: ``[V, H, W]`` float, :math:`\\ge 0`: the layer maps upsampled (bilinear) to
            the image size.
        layer_maps: ``[V, h, w]`` float, :math:`\\ge 0`: the maps at the layer's
            resolution, :math:`\\mathrm{ReLU}(\\sum_k \\alpha_k A^k)`.
        actions: ``[T, D_a]`` the normalised action chunk of the replayed sampling (the
            plan's, given the generator state the plan started from).
    """

    maps: Tensor
    layer_maps: Tensor
    actions: Tensor


def image_encoder_of(policy: Any) -> ImageObservationEncoder:
    """The :class:`ImageObservationEncoder` of an image policy: the policy's encoder, or the
    one image encoder of a :class:`ConcatObservationEncoder` (``image_pointcloud``).

    Raises:
        ValueError: ``policy`` is no :class:`Policy` or has no (single) image encoder; the
            message names what it has.
    """
    if not isinstance(policy, Policy):
        raise ValueError(f"Grad-CAM needs an image Policy, got {type(policy).__name__}")
    enc = policy.encoder
    if isinstance(enc, ImageObservationEncoder):
        return enc
    if isinstance(enc, ConcatObservationEncoder):
        found = [e for e in enc.encoders if isinstance(e, ImageObservationEncoder)]
        if len(found) == 1:
            return found[0]
        parts = [type(e).__name__ for e in enc.encoders]
        raise ValueError(
            f"Grad-CAM needs exactly one ImageObservationEncoder; the policy's "
            f"ConcatObservationEncoder holds {parts}"
        )
    raise ValueError(
        f"Grad-CAM needs an image policy (an ImageObservationEncoder, alone or in a "
        f"ConcatObservationEncoder); this policy's encoder is {type(enc).__name__}"
    )


def _replay_generator(generator: torch.Generator | None) -> torch.Generator | None:
    """A new generator in ``generator``'s state (``generator`` itself is not advanced)."""
    if generator is None:
        return None
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"`generator` must be a torch.Generator or None, got {type(generator)}")
    replay = torch.Generator(device=generator.device)
    replay.set_state(generator.get_state())
    return replay


def grad_cam(policy: Policy, batch: ObsBatch, generator: torch.Generator | None = None) -> GradCam:
    r"""Per-view Grad-CAM maps of an image policy's plan on the last stage of its ResNet
    (:attr:`ImageObservationEncoder.stages`, whichever backbone).

    A diffusion policy has no class score to explain, so the target is the executed
    action chunk projected on itself: with :math:`\mathbf{a}(\mathbf{x})` the first
    ``n_action_steps`` normalised actions that sampling with the plan's noise yields,

    .. math::
        y(\mathbf{x}) = \langle \mathbf{a}(\mathbf{x}),\,
            \mathrm{sg}[\mathbf{a}(\mathbf{x})] \rangle, \qquad
        \nabla y = J_{\mathbf{a}}^\top \mathbf{a},

    the change of the chunk along its own direction (:math:`\mathrm{sg}`: stop-gradient;
    half the gradient of :math:`\lVert\mathbf{a}\rVert^2`). Sampling is replayed with
    gradients (:meth:`~sir_pyg.policies.base.ActionHead.sample_with_grad`) from a copy
    of ``generator``, which must be in the state the plan's sampling started from: the
    same noise, so the replay reproduces the plan and the maps are deterministic given
    the generator's state. For view :math:`v` with stage activations :math:`A^k_v`,

    .. math::
        \alpha^k_v = \frac{1}{hw} \sum_{i,j} \frac{\partial y}{\partial A^k_{v,ij}},
        \qquad L_v = \mathrm{ReLU}\Big(\sum_k \alpha^k_v A^k_v\Big),

    upsampled bilinearly to the image size. The backbone is shared by the views, so each
    view has its own weights :math:`\alpha_v`. With FiLM the activations are the stage's
    output before its goal modulation. The shares of :func:`relevant_mass` do not depend
    on the target's scale.

    Args:
        policy (Policy): An image policy (see :func:`image_encoder_of`) in eval mode.
        batch (Batch): Its one-sample input
            (:meth:`~sir_pyg.policies.agent.PolicyAgent.batch`), on the policy's device.
        generator (torch.Generator, optional): In the state the plan's sampling started
            from (copied, not advanced). ``None`` draws from torch's default generator,
            so the replay is not the plan's. (default: :obj:`None`)

    Shapes:
        - **input:** batch field ``image`` :math:`(1, V, 3, H, W)` uint8
        - **output:** :attr:`GradCam.maps` :math:`(V, H, W)`, :attr:`GradCam.layer_maps`
          :math:`(V, h, w)`, :attr:`GradCam.actions` :math:`(T, D_a)`

    Raises:
        ValueError: not an image policy, the policy is in training mode, or the batch is
            not one sample of ``image`` :math:`(1, V, 3, H, W)`.
        ImportError: captum is not installed.
    """
    encoder = image_encoder_of(policy)
    if policy.training:
        raise ValueError(
            "grad_cam: the policy is in training mode; call policy.eval() first (BatchNorm "
            "would update its statistics and dropout would change the plan)"
        )
    if not isinstance(batch, BaseData):
        raise ValueError(
            f"grad_cam: an image policy's batch is one Batch, got {type(batch).__name__}"
        )
    if c.IMAGE not in batch:
        raise ValueError(f"grad_cam: the batch has no `{c.IMAGE}` field: {sorted(batch.keys())}")
    image = batch[c.IMAGE]
    if image.dim() != 5 or image.size(0) != 1:
        raise ValueError(
            f"grad_cam: `{c.IMAGE}` must be one sample [1, V, 3, H, W], got {tuple(image.shape)}"
        )
    try:
        from captum.attr import LayerAttribution, LayerGradCam
    except ImportError as err:  # an optional dependency
        raise ImportError(
            "grad_cam needs captum: pip install 'sir_pyg[suite]' (or captum>=0.7)"
        ) from err

    replayed: list[Tensor] = []

    def target(img: Tensor) -> Tensor:
        obs = copy.copy(batch)  # shallow: the other fields are shared, not copied
        obs[c.IMAGE] = img
        cond, _ = policy.encode(obs, losses=False)
        actions = policy.head.sample_with_grad(cond, generator=_replay_generator(generator))
        replayed.append(actions.detach())
        executed = actions[:, : policy.n_action_steps]
        return (executed * executed.detach()).flatten(1).sum(1)

    low = LayerGradCam(target, encoder.stages[-1]).attribute(image, relu_attributions=True)
    assert isinstance(low, Tensor)
    size = (int(image.shape[-2]), int(image.shape[-1]))
    maps = LayerAttribution.interpolate(low, size, interpolate_mode="bilinear")
    return GradCam(maps=maps[:, 0].detach(), layer_maps=low[:, 0].detach(), actions=replayed[-1][0])


def relevant_mass(maps: Tensor, masks: Tensor) -> list[GradCamShare]:
    r"""Per view, the share of a map's mass on a mask and the mask's area fraction.

    .. math::
        \text{share}_v = \frac{\sum_p M_{v,p} R_{v,p}}{\sum_p M_{v,p}}, \qquad
        \text{relevant\_area}_v = \frac{1}{HW} \sum_p R_{v,p}

    with ``share`` ``None`` where :math:`\sum_p M_{v,p} = 0` (undefined, never 0/0).
    Sums in float64.

    Args:
        maps (Tensor): Non-negative attribution maps (e.g. :attr:`GradCam.maps`).
        masks (Tensor): Bool masks of the relevant pixels.

    Shapes:
        - **input:** maps :math:`(V, H, W)`, masks :math:`(V, H, W)`
        - **output:** :math:`V` :class:`GradCamShare`

    Raises:
        ValueError: the shapes differ, ``masks`` is not bool, or ``maps`` has a negative
            or non-finite value.
    """
    if maps.dim() != 3 or maps.shape != masks.shape:
        raise ValueError(
            f"relevant_mass: `maps` and `masks` must both be [V, H, W], got "
            f"{tuple(maps.shape)} and {tuple(masks.shape)}"
        )
    if masks.dtype != torch.bool:
        raise ValueError(f"relevant_mass: `masks` must be bool, got {masks.dtype}")
    m = maps.detach().to(torch.float64)
    if not torch.isfinite(m).all() or (m < 0).any():
        raise ValueError(
            "relevant_mass: `maps` must be finite and >= 0 (ReLU'd Grad-CAM maps), got "
            f"min {m.min().item()}, max {m.max().item()}"
        )
    r = masks.to(m.device)
    total = m.flatten(1).sum(1)
    on = (m * r).flatten(1).sum(1)
    area = r.flatten(1).to(torch.float64).mean(1)
    out = []
    for t, o, a in zip(total.tolist(), on.tolist(), area.tolist()):
        share = min(o / t, 1.0) if t > 0 else None
        out.append(GradCamShare(share=share, relevant_area=a))
    return out
