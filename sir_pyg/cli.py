"""Command line: a ``LightningCLI`` over sir_pyg's LightningModules and data modules.

    lightning fit -c conf/sir.yaml                      # the main job (also: make train)
    lightning fit -c conf/sir.yaml -c conf/variants/topk.yaml --trainer.max_epochs 3
    lightning fit -c conf/sir.yaml --ckpt_path last     # resume after a kill
    lightning test -c conf/sir.yaml --ckpt_path runs/sir/.../last.ckpt
    lightning fit -c conf/pretrain/crop_resnet8.yaml --print_config
    python -m sir_pyg ...                               # the same without the script

Configs name classes by import path (``class_path``/``init_args``), so every
``LightningModule``/``LightningDataModule`` of the package works without registration.
When the model is a :class:`~sir_pyg.training.PolicyModule`, its dimensions
(``node_dim``, ``edge_dim``, ``goal_dim``, ``action_dim``, ``proprio_dim``), ``views``,
``scene_graph`` and ``text_encoder`` are linked from the data module
(``link_arguments(..., apply_on="instantiate")``): configs never repeat them.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from lightning.pytorch.cli import LightningCLI

#: data-module attribute → PolicyModule argument, linked when both are instantiated.
POLICY_LINKS = (
    ("node_dim", "node_dim"),
    ("edge_dim", "edge_dim"),
    ("goal_dim", "goal_dim"),
    ("action_dim", "action_dim"),
    ("proprio_dim", "proprio_dim"),
    ("views", "views"),
    ("scene_graph", "scene_graph"),
    ("text_encoder", "text_encoder"),
)
POLICY_CLASSES = ("PolicyModule",)


class SirCLI(LightningCLI):
    """``LightningCLI`` that links the data module's dimensions into policy models."""

    link_policy: bool = False

    def before_instantiate_classes(self) -> None:
        """Run folders follow ``trainer.default_root_dir``: a ``ModelCheckpoint`` without
        ``dirpath`` writes to ``<root>/checkpoints`` (so ``--ckpt_path last`` finds the last
        checkpoint of a killed run) and a ``RolloutEvaluation`` with a relative
        ``out_dir`` writes under ``<root>``; variant configs then only set the root."""
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        trainer = cfg.get("trainer")
        if trainer is None:
            return
        root = trainer.get("default_root_dir") or "."
        for cb in trainer.get("callbacks") or []:
            path = str(cb.get("class_path", "")) if hasattr(cb, "get") else ""
            args = cb.get("init_args") if hasattr(cb, "get") else None
            if args is None:
                continue
            if path.endswith("ModelCheckpoint") and args.get("dirpath") is None:
                args["dirpath"] = str(Path(root) / "checkpoints")
            if path.endswith("RolloutEvaluation"):
                out = args.get("out_dir")
                if out is not None and not Path(str(out)).is_absolute():
                    args["out_dir"] = str(Path(root) / str(out))

    def add_arguments_to_parser(self, parser: Any) -> None:
        if self.link_policy:
            for source, target in POLICY_LINKS:
                parser.link_arguments(
                    f"data.{source}", f"model.init_args.{target}", apply_on="instantiate"
                )


def _model_class(args: Sequence[str]) -> str | None:
    """The model ``class_path`` named by the command line or its ``-c`` configs (the last
    one wins), without parsing them with the CLI."""
    found: str | None = None
    items = list(args)
    for i, arg in enumerate(items):
        value: str | None = None
        if arg in ("-c", "--config") and i + 1 < len(items):
            path = Path(items[i + 1])
            if path.is_file():
                cfg = yaml.safe_load(path.read_text()) or {}
                model = cfg.get("model") if isinstance(cfg, dict) else None
                if isinstance(model, dict) and "class_path" in model:
                    value = str(model["class_path"])
        elif arg in ("--model", "--model.class_path") and i + 1 < len(items):
            value = items[i + 1]
        elif arg.startswith(("--model=", "--model.class_path=")):
            value = arg.split("=", 1)[1]
        if value is not None:
            found = value
    return found


def main(args: Sequence[str] | None = None) -> LightningCLI:
    """Run the CLI on ``args`` (default: the process's command line)."""
    argv = list(args) if args is not None else sys.argv[1:]
    model = _model_class(argv) or ""
    cls = type(
        "SirCLI",
        (SirCLI,),
        {"link_policy": model.rsplit(".", 1)[-1] in POLICY_CLASSES},
    )
    return cls(
        subclass_mode_model=True,
        subclass_mode_data=True,
        save_config_kwargs={"overwrite": True},
        args=list(args) if args is not None else None,
        auto_configure_optimizers=False,
    )


def console() -> None:
    """Entry point of the ``lightning`` console script."""
    main()
