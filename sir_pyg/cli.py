"""Command line: a ``LightningCLI`` over sir_pyg's LightningModules and data modules.

    python -m sir_pyg fit -c conf/pretrain/crop_resnet8.yaml
    python -m sir_pyg fit -c conf/base.yaml -c conf/experiment.yaml --trainer.max_epochs 3
    python -m sir_pyg fit -c conf/pretrain/pointnet.yaml --print_config

Configs name classes by import path (``class_path``/``init_args``), so every
``LightningModule``/``LightningDataModule`` of the package works without registration.
"""

from __future__ import annotations

from collections.abc import Sequence

from lightning.pytorch.cli import LightningCLI


def main(args: Sequence[str] | None = None) -> LightningCLI:
    """Run the CLI on ``args`` (default: the process's command line)."""
    return LightningCLI(
        subclass_mode_model=True,
        subclass_mode_data=True,
        save_config_kwargs={"overwrite": True},
        args=list(args) if args is not None else None,
        auto_configure_optimizers=False,
    )
