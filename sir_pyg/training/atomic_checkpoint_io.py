"""Checkpoints written beside their target and renamed into place.

Lightning's ``TorchCheckpointIO`` writes through an fsspec transaction whose temporary
file lives in ``$TMPDIR``; when that is another filesystem than the run directory, the
final move is a copy that truncates the old ``last.ckpt`` first, and a kill during it
leaves a checkpoint that no longer loads (``--ckpt_path last`` then fails). A temporary
file in the target's own directory and ``os.replace`` keep either the old or the new
checkpoint whole.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.utilities.types import _PATH
from lightning.pytorch.plugins.io import TorchCheckpointIO

__all__ = ["AtomicCheckpointIO"]


def _remove_stale_temporaries(folder: Path) -> None:
    """Delete ``.<name>.tmp<pid>`` files of writers that no longer run (killed mid-save)."""
    for path in folder.glob(".*.tmp*"):
        pid = path.name.rsplit(".tmp", 1)[-1]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            path.unlink(missing_ok=True)
        except PermissionError:  # alive, another user's
            continue


class AtomicCheckpointIO(TorchCheckpointIO):
    """:class:`~lightning.pytorch.plugins.io.TorchCheckpointIO` that saves local
    checkpoints atomically (temporary file beside the target, fsync, ``os.replace``);
    remote URLs (``s3://`` and the like) keep Lightning's own path."""

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: _PATH, storage_options: Any | None = None
    ) -> None:
        target = str(path)
        if "://" in target and not target.startswith("file://"):
            super().save_checkpoint(checkpoint, path, storage_options)
            return
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options")
        final = Path(target.removeprefix("file://"))
        final.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_temporaries(final.parent)
        tmp = final.with_name(f".{final.name}.tmp{os.getpid()}")
        try:
            with open(tmp, "wb") as f:
                torch.save(checkpoint, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
        finally:
            tmp.unlink(missing_ok=True)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"
