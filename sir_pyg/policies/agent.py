"""From an environment observation to an action chunk: the policy's rollout agent.

:class:`PolicyAgent` applies the *same* observation transform and sample fields as the
training dataset (:func:`sir_pyg.data.window_dataset.with_sample_fields`), runs the policy
and reports the sub-graph of each view. It implements
:class:`~sir_pyg.policies.base.RolloutAgent`, so the rollout runner needs no torch or
Lightning knowledge.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch_geometric.data import Batch, Data

from sir_pyg import constants as c
from sir_pyg.data.observation import Observation
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.data.transforms.extract_instances import ExtractInstances
from sir_pyg.data.transforms.view_transform import EncodedViewTransform
from sir_pyg.data.window_dataset import with_sample_fields
from sir_pyg.policies.base import ObsBatch, ObservationEncoding, ViewSubgraph
from sir_pyg.policies.grad_cam import grad_cam as compute_grad_cam
from sir_pyg.policies.grad_cam import image_encoder_of, relevant_mass
from sir_pyg.policies.policy import Policy
from sir_pyg.text import TextEncoder, make_text_encoder
from sir_pyg.text.base import EmbeddingCache


def collate_sample(sample: dict[str, Data] | Data) -> ObsBatch:
    """A one-sample batch in the layout PyG's ``DataLoader`` produces."""
    if isinstance(sample, dict):
        return {view: collate_one(g) for view, g in sample.items()}
    return collate_one(sample)


def collate_one(data: Data) -> Batch:
    """``Batch.from_data_list([data])`` without the general collate's per-attribute work
    (a noticeable share of a control step for one small graph): for one graph, collating
    copies each tensor (a leading dimension added where PyG's ``__cat_dim__`` is ``None``
    or the tensor is 0-d), wraps every other value in a list, and adds ``batch``/``ptr``.
    The result equals PyG's, slice and increment records included (tested); anything but
    a plain ``Data`` of tensors, lists and strings goes through PyG's collate."""
    if type(data) is not Data or not all(
        isinstance(v, (Tensor, list, str)) for v in data.to_dict().values()
    ):
        return Batch.from_data_list([data])
    out = Batch()
    slices: dict[str, Tensor] = {}
    incs: dict[str, Tensor | None] = {}
    for key, value in data.items():
        if isinstance(value, Tensor):
            cat_dim = data.__cat_dim__(key, value)
            if cat_dim is None or value.dim() == 0:
                value = value.unsqueeze(0)
            out[key] = value.clone()
            slices[key] = torch.tensor([0, value.size(cat_dim or 0)])
            incs[key] = torch.zeros(1, dtype=torch.long)
        else:
            out[key] = [value]
            slices[key] = torch.tensor([0, 1])
            incs[key] = None
    n = data.num_nodes
    if n is not None:
        device = data.x.device if isinstance(data.get("x"), Tensor) else None
        out.batch = torch.zeros(n, dtype=torch.long, device=device)
        out.ptr = torch.tensor([0, n], device=device)
    out._num_graphs = 1
    out._slice_dict = slices
    out._inc_dict = incs
    return out


def subgraphs(enc: ObservationEncoding, index: int = 0) -> dict[str, ViewSubgraph]:
    """The kept sub-graph of graph ``index`` of every view of an encoding."""
    out: dict[str, ViewSubgraph] = {}
    for view, mask in enc.node_masks.items():
        graphs = enc.graphs[view]
        sel = mask.batch == index
        names = graphs[c.NAMES][index] if c.NAMES in graphs else []
        out[view] = ViewSubgraph(
            names=[str(n) for n in names],
            kept=mask.mask[sel].tolist(),
            score=[round(v, 5) for v in mask.score[sel].tolist()],
            weight=[round(v, 5) for v in mask.weight[sel].tolist()],
        )
    return out


class PolicyAgent:
    """Runs a :class:`Policy` on live observations.

    Args:
        policy: the trained policy (put in eval mode here).
        scene_graph: the data's observation transform settings (from training).
        text_encoder: goal encoder (name or instance; must be the one used in training).
        seed: seed of the action sampler (each :meth:`reset` restarts it). (default: ``0``)
        compile: compile the action head's sampler and the scene-graph encoders with
            :func:`torch.compile` (:meth:`Policy.compile_for_inference`) and the
            transform's frozen node encoders
            (:meth:`~sir_pyg.data.transforms.EncodedViewTransform.compile_encoder`): the
            small ops of the sampler and the graph encoder are bound by per-op overhead,
            which compiling removes for the most part (``docs/benchmarks.md``, "Control
            step"). On CPU each part is compiled with Inductor's C++ wrapper (less
            per-call overhead; falls back to the plain settings, then to eager). The
            first :meth:`plan` compiles, which runs Inductor's code generation and a C++
            compiler: minutes on a small CPU with an empty Inductor cache, much less with
            a warm one (``docs/benchmarks.md``, "Compiled agent"). For long deployments,
            not short evaluations. (default: ``False``)
        policy_threads: CPU intra-op threads while the policy runs (graph encoder and
            action head), set with :func:`torch.set_num_threads` for the call and restored
            after it; the transform (the crop encoder's convolutions, which do gain from
            more threads) keeps the process's setting. The policy's ops are small (~16
            nodes, 10 action tokens), so on CPU a second thread costs them more in
            synchronisation than it saves (``docs/benchmarks.md``, "Control step", the
            ``policy_threads=1`` row). The setting is process-wide while it lasts: do not
            run other torch work in parallel threads meanwhile. ``None`` leaves the
            threads alone. (default: ``None``)
        grad_cam: for image policies, also compute each plan's per-camera Grad-CAM
            summary (:func:`~sir_pyg.policies.grad_cam.grad_cam` on a replay of the plan's
            sampling from the generator state it started from, then
            :func:`~sir_pyg.policies.grad_cam.relevant_mass` on the relevant objects'
            pixels, :meth:`~sir_pyg.data.transforms.ExtractInstances.masks_of` with the
            settings' ``min_pixels`` and ``opening``), left in :attr:`last_grad_cam`. The
            replay draws from a copy of the generator, so the executed chunks and the
            generator's later states are the same as without it. Needs captum; a
            backward pass through the ResNet per plan. (default: ``False``)

    Attributes:
        last_grad_cam: the last :meth:`plan`'s Grad-CAM summaries as recorded, camera →
            ``{"share": float | None, "relevant_area": float}``; ``None`` without
            ``grad_cam`` (the rollout runner records it in the plan when set).
    """

    def __init__(
        self,
        policy: Policy,
        scene_graph: SceneGraphConfig,
        text_encoder: TextEncoder | str = "minilm",
        seed: int = 0,
        compile: bool = False,
        policy_threads: int | None = None,
        grad_cam: bool = False,
    ) -> None:
        if policy_threads is not None and (
            isinstance(policy_threads, bool)
            or not isinstance(policy_threads, int)
            or policy_threads < 1
        ):
            raise ValueError(
                f"`policy_threads` must be None or an int >= 1, got {policy_threads!r}"
            )
        self.policy_threads = policy_threads
        self.grad_cam = bool(grad_cam)
        self.last_grad_cam: dict[str, dict[str, float | None]] | None = None
        if self.grad_cam:
            image_encoder_of(policy)  # a ValueError naming the encoder of other policies
        self.policy = policy.eval()
        self.compiled = policy.compile_for_inference() if compile else False
        self.config = scene_graph
        self.transform = scene_graph.build_transform()
        # The relevant objects' pixels as the scene-graph nodes cover them (same cleaning).
        self._relevant_pixels = (
            ExtractInstances(list(scene_graph.cameras), scene_graph.min_pixels, scene_graph.opening)
            if self.grad_cam
            else None
        )
        if compile:  # the frozen node encoders of the transform, too
            for stage in self.transform.transforms:
                if isinstance(stage, EncodedViewTransform):
                    stage.compile_encoder()
        self.text = (
            make_text_encoder(text_encoder) if isinstance(text_encoder, str) else text_encoder
        )
        if self.text.dim != policy.goal_dim:
            raise ValueError(
                f"text encoder {self.text.name!r} gives {self.text.dim}-d goals, the policy "
                f"expects {policy.goal_dim}"
            )
        self.goals = EmbeddingCache(self.text)
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)

    def reset(self) -> None:
        self.policy.reset()
        self.generator.manual_seed(self.seed)

    def batch(self, obs: Observation) -> ObsBatch:
        """The one-sample policy input of an observation."""
        out = self.transform(obs)
        single = not isinstance(out, dict)
        proprio = obs.proprio if self.policy.proprio_dim > 0 else None
        if self.policy.proprio_dim > 0 and proprio is None:
            raise ValueError("the policy uses proprioception but the observation has none")
        sample = with_sample_fields(out, single, self.goals[obs.instruction], proprio=proprio)
        return collate_sample(sample)

    def plan(self, obs: Observation) -> tuple[np.ndarray, dict[str, ViewSubgraph]]:
        self.last_grad_cam = None
        device = next(self.policy.parameters()).device
        batch = self.batch(obs)
        batch = (
            {k: v.to(device) for k, v in batch.items()}
            if isinstance(batch, dict)
            else batch.to(device)
        )
        replay = self._replay_generator(device) if self.grad_cam else None
        threads = torch.get_num_threads()
        if self.policy_threads is not None and self.policy_threads != threads:
            torch.set_num_threads(self.policy_threads)
            try:
                actions, enc = self.policy.plan(batch, generator=self._generator(device))
            finally:
                torch.set_num_threads(threads)
        else:
            actions, enc = self.policy.plan(batch, generator=self._generator(device))
        chunk = actions[0, : self.policy.n_action_steps].detach().cpu().numpy().astype(np.float64)
        if self.grad_cam:
            self.last_grad_cam = self._grad_cam(obs, batch, replay)
        return chunk, subgraphs(enc)

    def _generator(self, device: torch.device) -> Any:
        return self.generator if device.type == "cpu" else None

    def _replay_generator(self, device: torch.device) -> torch.Generator:
        """A generator in the state the next plan's sampling starts from: a copy of
        :attr:`generator` on CPU, of the device's default generator on CUDA (what
        :meth:`_generator` leaves the sampler to draw from)."""
        replay = torch.Generator(device=device)
        if device.type == "cpu":
            replay.set_state(self.generator.get_state())
        elif device.type == "cuda":
            replay.set_state(torch.cuda.get_rng_state(device))
        else:
            raise ValueError(
                f"grad_cam replays the plan's sampling on CPU or CUDA; the policy is on {device}"
            )
        return replay

    def _grad_cam(
        self, obs: Observation, batch: ObsBatch, replay: torch.Generator | None
    ) -> dict[str, dict[str, float | None]]:
        """Per camera (in token order), the Grad-CAM summary of the plan just made."""
        assert self._relevant_pixels is not None
        cameras = list(self.config.cameras)
        pixels = self._relevant_pixels.masks_of(obs, obs.relevant)
        masks = torch.from_numpy(np.stack([pixels[cam] for cam in cameras]))
        maps = compute_grad_cam(self.policy, batch, generator=replay).maps
        shares = relevant_mass(maps, masks)
        return {cam: share.to_json() for cam, share in zip(cameras, shares)}

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(views={self.config.views}, text={self.text.name!r}, "
            f"compiled={self.compiled}"
            + (f", policy_threads={self.policy_threads}" if self.policy_threads else "")
            + (", grad_cam=True)" if self.grad_cam else ")")
        )
