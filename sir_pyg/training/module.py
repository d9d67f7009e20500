"""The thin LightningModule around :class:`~sir_pyg.policies.policy.Policy`."""

from __future__ import annotations

import dataclasses
import functools
import inspect
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.plugins.precision import MixedPrecision
from torch import Tensor

from sir_pyg import constants as c
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.policies.base import ObsBatch, RolloutAgent
from sir_pyg.policies.builders import HEADS, OBSERVATIONS, build_policy
from sir_pyg.policies.policy import Policy, reference_view
from sir_pyg.policies.settings import (
    SETTINGS_KEYS,
    BCTransformerHeadSettings,
    DiffusionHeadSettings,
    GraphEncoderSettings,
    Head,
    ImageEncoderSettings,
    Observation,
    PointCloudEncoderSettings,
    resolve_settings,
    used_settings,
)
from sir_pyg.safe_load import load_torch_file
from sir_pyg.training.schedule import warmup_step_decay


def model_name(hparams: Mapping[str, Any]) -> str:
    """Short name for result tables from a :class:`PolicyModule`'s hyperparameters (also a
    checkpoint's): the sparsification variant (``fc_graph`` for ``none``) or the observation
    baseline (``_own`` added when its image encoder starts from the project's own crop
    encoder, ``image_own``), with ``+bc`` for the BC-Transformer head."""
    if hparams.get("observation", "graph") == "graph":
        variant = (hparams.get("graph") or {}).get("variant", c.VARIANT_SIR)
        name = "fc_graph" if variant == c.VARIANT_NONE else str(variant)
    else:
        name = str(hparams["observation"])
        if (hparams.get("image") or {}).get("backbone") == "crop_encoder":
            name += "_own"
    return name + ("+bc" if hparams.get("head") == "bc_transformer" else "")


class PolicyModule(L.LightningModule):
    """Trains a :class:`Policy` (SIR, its sparsification ablations, the image/point-cloud
    baselines; diffusion or BC-Transformer head) with AdamW and the authors' schedule.

    Dimensions (``node_dim``, ``edge_dim``, ``goal_dim``, ``action_dim``, ``proprio_dim``)
    and the data's ``scene_graph``/``text_encoder`` are linked from the data module by the
    CLI; the action statistics are copied from the data module at the start of fitting
    and saved in the state dict.

    Each settings argument takes its dataclass or a plain dict of its fields (converted and
    checked); the model reads those of its observation and head, and its hyperparameters
    hold them as plain dicts (``None`` for the settings it does not read).

    Args:
        observation: ``graph``, ``image``, ``image_film``, ``pointcloud`` or
            ``image_pointcloud``. (default: ``"graph"``)
        head: ``diffusion`` or ``bc_transformer``. (default: ``"diffusion"``)
        node_dim / edge_dim: scene-graph feature sizes (graph policies).
        goal_dim: instruction embedding size. (default: ``384``, MiniLM)
        action_dim: action size. (default: ``7``, OSC_POSE)
        proprio_dim: proprioception size, 0 to not use it. (default: ``0``)
        views: view names in token order. (default: the two agent views)
        chunk: actions per chunk. (default: ``10``)
        token_dim: width of the condition tokens. (default: ``128``)
        graph: the graph encoder's settings
            (:class:`~sir_pyg.policies.settings.GraphEncoderSettings`; ``observation:
            graph``). (default: ``None``, the defaults)
        image: the image encoder's settings
            (:class:`~sir_pyg.policies.settings.ImageEncoderSettings`; ``image``,
            ``image_film``, ``image_pointcloud``). (default: ``None``)
        pointcloud: the point-cloud encoder's settings
            (:class:`~sir_pyg.policies.settings.PointCloudEncoderSettings`; ``pointcloud``,
            ``image_pointcloud``). (default: ``None``)
        diffusion / bc_transformer: the settings of the head of that name
            (:class:`~sir_pyg.policies.settings.DiffusionHeadSettings`,
            :class:`~sir_pyg.policies.settings.BCTransformerHeadSettings`).
            (default: ``None``)
        encoder / head_kwargs: the encoder's / head's settings as one plain dict, the form
            of checkpoints written before the typed settings (see
            :func:`~sir_pyg.policies.settings.resolve_settings`); configs use the typed
            keys above. (default: ``None``)
        normalization: action normalisation. (default: ``"minmax"``)
        n_action_steps: actions executed per chunk in rollouts. (default: ``chunk``)
        lr / weight_decay: AdamW. (default: ``1e-4`` / ``1e-3``, the authors')
        warmup_fraction / warmup_start / decay_every_fraction / decay_factor: schedule
            (:func:`~sir_pyg.training.schedule.warmup_step_decay`).
        scene_graph / text_encoder: the data's observation settings (for rollouts).
    """

    def __init__(
        self,
        observation: Observation = "graph",
        head: Head = "diffusion",
        node_dim: int = 0,
        edge_dim: int = 0,
        goal_dim: int = 384,
        action_dim: int = 7,
        proprio_dim: int = 0,
        views: list[str] | None = None,
        chunk: int = c.ACTION_CHUNK,
        token_dim: int = 128,
        graph: GraphEncoderSettings | None = None,
        image: ImageEncoderSettings | None = None,
        pointcloud: PointCloudEncoderSettings | None = None,
        diffusion: DiffusionHeadSettings | None = None,
        bc_transformer: BCTransformerHeadSettings | None = None,
        encoder: dict[str, Any] | None = None,
        head_kwargs: dict[str, Any] | None = None,
        normalization: str = "minmax",
        n_action_steps: int | None = None,
        lr: float = 1e-4,
        weight_decay: float = 1e-3,
        warmup_fraction: float = 0.05,
        warmup_start: float = 0.1,
        decay_every_fraction: float = 0.1,
        decay_factor: float = 0.5,
        scene_graph: SceneGraphConfig | dict[str, Any] | None = None,
        text_encoder: str = "minilm",
    ) -> None:
        super().__init__()
        if observation not in OBSERVATIONS:
            raise ValueError(
                f"model.observation must be one of {OBSERVATIONS}, got {observation!r}"
            )
        if head not in HEADS:
            raise ValueError(f"model.head must be one of {HEADS}, got {head!r}")
        views = list(views) if views is not None else ["agentview_left", "agentview_right"]
        if isinstance(scene_graph, dict):
            scene_graph = SceneGraphConfig.from_dict(scene_graph)
        settings = resolve_settings(
            observation,
            head,
            {
                "graph": graph,
                "image": image,
                "pointcloud": pointcloud,
                "diffusion": diffusion,
                "bc_transformer": bc_transformer,
            },
            encoder=encoder,
            head_kwargs=head_kwargs,
        )
        self.save_hyperparameters()
        # Plain data in checkpoints (loadable with weights_only=True); the plain-dict forms
        # are folded into the typed settings.
        self.hparams["scene_graph"] = _plain(scene_graph)
        self.hparams["views"] = views
        self.hparams.update({k: _plain(v) for k, v in settings.items()})
        self.hparams.update(encoder=None, head_kwargs=None)
        self.scene_graph = scene_graph
        self.text_encoder = text_encoder
        self.policy: Policy = build_policy(
            observation=observation,
            head=head,
            node_dim=node_dim,
            edge_dim=edge_dim,
            goal_dim=goal_dim,
            action_dim=action_dim,
            proprio_dim=proprio_dim,
            views=views,
            chunk=chunk,
            token_dim=token_dim,
            **settings,  # type: ignore[arg-type]
            normalization=normalization,
            n_action_steps=n_action_steps,
        )

    @property
    def model_name(self) -> str:
        """:func:`model_name` of this module's hyperparameters."""
        return model_name(self.hparams)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse a checkpoint written by a model with other settings."""
        theirs = _comparable(checkpoint.get("hyper_parameters") or {})
        ours = _comparable(self.hparams)
        diff = {
            k: (theirs[k], v)
            for k, v in ours.items()
            if k in STRUCTURAL_HPARAMS and k in theirs and theirs[k] != v
        }
        if diff:
            lines = ", ".join(
                f"{k}: checkpoint {a!r} vs config {b!r}" for k, (a, b) in diff.items()
            )
            raise ValueError(
                f"the checkpoint was written by a model with other settings ({lines}); "
                "resume with the config that wrote it, or start a new run"
            )

    # -- data statistics -------------------------------------------------------------------
    def on_fit_start(self) -> None:
        dm = getattr(self.trainer, "datamodule", None)
        stats = getattr(dm, "action_stats", None)
        if stats is not None and not self.policy.normalizer.fitted:
            self.policy.normalizer.set_stats(
                **{k: v.to(self.device) for k, v in stats.to_dict().items()}
            )
        if not self.policy.normalizer.fitted:
            raise RuntimeError(
                "no action statistics: the data module must provide `action_stats` "
                "(DemoDataModule does after setup())"
            )

    # -- steps -------------------------------------------------------------------------------
    def forward(self, batch: ObsBatch) -> tuple[Tensor, dict[str, Any]]:
        return self.policy(batch)

    def _step(self, batch: ObsBatch, stage: str) -> Tensor:
        loss, info = self.policy(batch)
        n = int(reference_view(batch).num_graphs)
        if not torch.isfinite(loss):
            ckpt = getattr(self.trainer.checkpoint_callback, "last_model_path", "") or "none yet"
            raise FloatingPointError(
                f"non-finite {stage} loss {loss.item()} at epoch {self.current_epoch}, step "
                f"{self.global_step} (action {info['loss/action'].item():.4g}, aux "
                f"{info['loss/aux'].item():.4g}); stopping. Last good checkpoint: {ckpt}. "
                "Lower model.lr or check the data for NaN/inf."
            )
        self.log(f"{stage}/loss", loss, prog_bar=True, batch_size=n, sync_dist=stage != "train")
        for key, value in info.items():
            if key.startswith("loss/"):
                self.log(f"{stage}/{key}", value, batch_size=n, sync_dist=stage != "train")
        enc = info["encoding"]
        for view, mask in enc.node_masks.items():
            kept = mask.mask.float()
            self.log(f"{stage}/kept_nodes/{view}", kept.sum() / n, batch_size=n)
            graphs = enc.graphs[view]
            if c.RELEVANT in graphs:
                rel = graphs[c.RELEVANT].bool()
                frac = (mask.mask & rel).sum() / rel.sum().clamp_min(1)
                self.log(f"{stage}/relevant_kept/{view}", frac.float(), batch_size=n)
        return loss

    def training_step(self, batch: ObsBatch, batch_idx: int) -> Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: ObsBatch, batch_idx: int) -> Tensor:
        return self._step(batch, "val")

    def test_step(self, batch: ObsBatch, batch_idx: int) -> Tensor:
        return self._step(batch, "test")

    def predict_step(self, batch: ObsBatch, batch_idx: int) -> Tensor:
        return self.policy.predict_action_chunk(batch)

    # -- optimisation ----------------------------------------------------------------------
    def configure_optimizers(self) -> Any:
        hp: Any = self.hparams
        opt = self.build_optimizer()
        total = max(1, int(self.trainer.estimated_stepping_batches))
        fn = functools.partial(
            warmup_step_decay,
            total_steps=total,
            warmup_fraction=hp.warmup_fraction,
            warmup_start=hp.warmup_start,
            decay_every_fraction=hp.decay_every_fraction,
            decay_factor=hp.decay_factor,
        )
        sched = torch.optim.lr_scheduler.LambdaLR(opt, fn)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def build_optimizer(self) -> torch.optim.AdamW:
        """AdamW over all parameters (``lr``, ``weight_decay``), with its fused kernel: one
        pass over all parameters instead of ~10 small ops per tensor, which is PyTorch's
        default on CPU (for the default job on 2 cores: optimizer step 62 -> 12 ms, training
        step ~10 % faster). The per-tensor loop is kept under Lightning's mixed precision,
        which refuses gradient clipping with an optimizer that unscales inside ``step``
        (fused AdamW does), and for parameters on a device without the kernel."""
        hp: Any = self.hparams
        params = list(self.parameters())
        trainer = self._trainer
        mixed = trainer is not None and isinstance(trainer.precision_plugin, MixedPrecision)
        fused = not mixed and all(
            p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params
        )
        return torch.optim.AdamW(params, lr=hp.lr, weight_decay=hp.weight_decay, fused=fused)

    # -- rollouts --------------------------------------------------------------------------
    def agent_factory(self) -> Callable[[], RolloutAgent]:
        """A picklable zero-argument callable building a rollout agent with the current
        weights (for the rollout runner's worker processes)."""
        state = {k: v.detach().cpu().clone() for k, v in self.state_dict().items()}
        return AgentFactory(dict(self.hparams), state)

    def untrained_agent_factory(self) -> Callable[[], RolloutAgent]:
        """Like :meth:`agent_factory` with freshly initialised weights (the same
        hyperparameters and action statistics): the untrained baseline of an evaluation."""
        with torch.random.fork_rng():
            torch.manual_seed(0)
            fresh = PolicyModule(**init_hparams(self.hparams))
        fresh.policy.normalizer.load_state_dict(self.policy.normalizer.state_dict())
        state = {k: v.detach().cpu().clone() for k, v in fresh.state_dict().items()}
        return AgentFactory(dict(self.hparams), state)


class AgentFactory:
    """Rebuilds a :class:`PolicyModule` from its hyperparameters and weights, and wraps its
    policy in a :class:`~sir_pyg.policies.agent.PolicyAgent` (picklable); ``compile``,
    ``policy_threads`` and ``grad_cam`` are the agent's
    (:class:`~sir_pyg.policies.agent.PolicyAgent`)."""

    def __init__(
        self,
        hparams: dict[str, Any],
        state_dict: dict[str, Tensor],
        seed: int = 0,
        compile: bool = False,
        policy_threads: int | None = None,
        grad_cam: bool = False,
    ) -> None:
        if hparams.get("scene_graph") is None:
            raise ValueError(
                "the model has no `scene_graph` settings (link data.scene_graph to "
                "model.scene_graph): it cannot turn observations into its inputs"
            )
        if grad_cam:
            observation = str(hparams.get("observation", "graph"))
            if "image" not in used_settings(observation, str(hparams.get("head", "diffusion"))):
                # Refused here, before rollout workers start and each fails alike.
                raise ValueError(
                    f"grad_cam needs an image policy; this model's observation is {observation!r}"
                )
        self.hparams = hparams
        self.state_dict = state_dict
        self.seed = seed
        self.compile = compile
        self.policy_threads = policy_threads
        self.grad_cam = grad_cam

    @classmethod
    def from_checkpoint(
        cls, checkpoint: str | Path, trust_checkpoint: bool = False, **options: Any
    ) -> AgentFactory:
        """The factory of a Lightning checkpoint of :class:`PolicyModule`, read with
        ``torch.load(weights_only=True)`` unless ``trust_checkpoint``; ``options`` are the
        factory's (``seed``, ``compile``, ``policy_threads``, ``grad_cam``).

        Raises:
            FileNotFoundError: no such file.
            UntrustedFileError: the file holds pickled objects and ``trust_checkpoint`` is
                off.
            ValueError: not a readable torch file, or not a :class:`PolicyModule`
                checkpoint.
        """
        ckpt = load_torch_file(checkpoint, what="policy checkpoint", trust=trust_checkpoint)
        if not isinstance(ckpt, dict) or "hyper_parameters" not in ckpt or "state_dict" not in ckpt:
            raise ValueError(f"{checkpoint}: not a PolicyModule checkpoint (no hyper_parameters)")
        return cls(ckpt["hyper_parameters"], ckpt["state_dict"], **options)

    def module(self) -> PolicyModule:
        module = PolicyModule(**init_hparams(self.hparams))
        module.load_state_dict(self.state_dict)
        return module.eval()

    def __call__(self) -> RolloutAgent:
        from sir_pyg.policies.agent import PolicyAgent

        module = self.module()
        assert module.scene_graph is not None
        return PolicyAgent(
            module.policy,
            module.scene_graph,
            module.text_encoder,
            seed=self.seed,
            compile=getattr(self, "compile", False),  # factories pickled before the options
            policy_threads=getattr(self, "policy_threads", None),
            grad_cam=getattr(self, "grad_cam", False),
        )


#: Settings that change the model's parameters or inputs: a checkpoint must agree on them.
STRUCTURAL_HPARAMS = (
    "observation",
    "head",
    "node_dim",
    "edge_dim",
    "goal_dim",
    "action_dim",
    "proprio_dim",
    "views",
    "chunk",
    "token_dim",
    *SETTINGS_KEYS,
    "normalization",
    "scene_graph",
    "text_encoder",
)


def init_hparams(hparams: Any) -> dict[str, Any]:
    """The saved hyperparameters that are :class:`PolicyModule` arguments (LightningCLI adds
    bookkeeping entries such as ``_class_path``)."""
    names = set(inspect.signature(PolicyModule.__init__).parameters) - {"self"}
    return {k: v for k, v in dict(hparams).items() if k in names}


def _comparable(hparams: Any) -> dict[str, Any]:
    """Plain hyperparameters with the settings as the model reads them (defaults filled
    in, plain-dict forms of older checkpoints folded in), so that equal models compare
    equal whichever form wrote them."""
    hp = {str(k): v for k, v in dict(hparams).items()}
    try:
        settings = resolve_settings(
            hp.get("observation", "graph"),
            hp.get("head", "diffusion"),
            {k: hp.get(k) for k in SETTINGS_KEYS},
            encoder=hp.get("encoder"),
            head_kwargs=hp.get("head_kwargs"),
        )
    except (ValueError, TypeError):
        settings = {}  # settings this version cannot read: compared as written
    hp.update(settings)
    scene_graph = hp.get("scene_graph")
    if isinstance(scene_graph, dict):
        # Settings added to SceneGraphConfig later compare equal at their defaults.
        defaults = dataclasses.asdict(SceneGraphConfig())
        hp["scene_graph"] = {**defaults, **scene_graph}
    return {k: _plain(v) for k, v in hp.items()}


def _plain(value: Any) -> Any:
    """Dataclasses → dicts, tuples → lists (recursively): comparable, weights_only-safe."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _plain(dataclasses.asdict(value))
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def load_agent(
    checkpoint: str,
    seed: int = 0,
    compile: bool = False,
    policy_threads: int | None = None,
    trust_checkpoint: bool = False,
    grad_cam: bool = False,
) -> RolloutAgent:
    """A rollout agent from a Lightning checkpoint of :class:`PolicyModule` (``compile``
    and ``policy_threads``: :class:`~sir_pyg.policies.agent.PolicyAgent`'s, for
    deployments: a one-time compilation, then a faster control step; ``grad_cam``: its
    per-plan Grad-CAM summaries, image policies only).

    The checkpoint is read with ``torch.load(weights_only=True)``: the module saves plain
    hyperparameters, so its own checkpoints need nothing more. A file holding other
    pickled objects is refused (:class:`~sir_pyg.safe_load.UntrustedFileError`) unless
    ``trust_checkpoint=True``, which runs whatever code its pickles name.

    Raises:
        FileNotFoundError: no such file.
        UntrustedFileError: the file holds pickled objects and ``trust_checkpoint`` is off.
        ValueError: not a readable torch file, or not a :class:`PolicyModule` checkpoint.
    """
    return AgentFactory.from_checkpoint(
        checkpoint,
        trust_checkpoint,
        seed=seed,
        compile=compile,
        policy_threads=policy_threads,
        grad_cam=grad_cam,
    )()
