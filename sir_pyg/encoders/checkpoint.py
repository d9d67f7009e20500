"""Saving and loading the frozen pre-trained node-feature encoders.

A checkpoint is one :func:`torch.save` file holding plain data only, so it loads with
``weights_only=True`` (no pickled classes, no code run on load)::

    {
        "state_dict": {name: tensor, ...},            # on the CPU
        "meta": {
            "class": "ResNet8",                       # a name in ENCODER_REGISTRY
            "config": {"embedding_dim": 37, ...},     # module.config()
            "sir_pyg_version": "0.1.0",
            ...                                       # the caller's own keys
        },
    }

:func:`load_encoder` rebuilds the module from the class name and config, loads the weights
strictly and returns it frozen (``eval()``, no gradients).
"""

from __future__ import annotations

import importlib
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

# Importing the modules registers their classes.
from sir_pyg.encoders import crop_decoder, pointnet, resnet8, resnet18  # noqa: F401
from sir_pyg.encoders._registry import ENCODER_REGISTRY, build_module, module_spec

__all__ = ["atomic_torch_save", "load_encoder", "read_checkpoint", "save_encoder"]

#: Registered classes whose modules import this one (a top-level import would be a cycle):
#: imported when a checkpoint names them.
_LAZY_CLASSES = {"InstanceSegmenter": "sir_pyg.encoders.instance_segmenter"}

_RESERVED = ("class", "config", "sir_pyg_version")


def _check_plain(where: str, value: object) -> None:
    """Raise unless ``value`` is built of None/bool/int/float/str/list/tuple/dict[str, ...]."""
    if value is None or isinstance(value, (bool, int, str)):
        return
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{where} must be finite, got {value!r}")
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_plain(f"{where}[{i}]", item)
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise ValueError(f"{where} keys must be str, got {key!r}")
            _check_plain(f"{where}[{key!r}]", item)
        return
    raise ValueError(
        f"{where} must hold only None, bool, int, float, str, list, tuple and dict values "
        f"(it is read back with weights_only=True), got {type(value).__name__}"
    )


def save_encoder(
    encoder: nn.Module, path: str | os.PathLike[str], meta: dict[str, Any] | None = None
) -> Path:
    r"""Save :obj:`encoder` (a registered class, e.g. :class:`~sir_pyg.encoders.ResNet8`) with
    its class name, constructor config and the sir_pyg version.

    The file is written to a temporary file beside :obj:`path` and then renamed, so a crash
    never leaves a half-written checkpoint; missing parent folders are created.

    Args:
        encoder (torch.nn.Module): The module to save; its class must be registered
            (:func:`~sir_pyg.encoders.register_encoder`) and have ``config()``.
        path (str or os.PathLike): Where to write.
        meta (dict, optional): Extra plain-data entries for ``checkpoint["meta"]`` (e.g. the
            training data, epochs, final loss); the keys ``"class"``, ``"config"`` and
            ``"sir_pyg_version"`` are reserved. (default: :obj:`None`)

    Returns:
        pathlib.Path: The path written.
    """
    from sir_pyg import __version__

    path = Path(path)
    spec = module_spec(encoder)
    _check_plain(f"{spec['class']}.config()", spec["config"])
    extra = dict(meta or {})
    if not isinstance(meta, (dict, type(None))):
        raise ValueError(f"`meta` must be a dict, got {type(meta).__name__}")
    clash = sorted(set(extra) & set(_RESERVED))
    if clash:
        raise ValueError(f"`meta` must not set the reserved key(s) {clash}")
    _check_plain("`meta`", extra)
    checkpoint = {
        "state_dict": {k: v.detach().cpu() for k, v in encoder.state_dict().items()},
        "meta": {
            "class": spec["class"],
            "config": spec["config"],
            "sir_pyg_version": __version__,
            **extra,
        },
    }
    atomic_torch_save(checkpoint, path)
    return path


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> Path:
    """``torch.save`` through a temporary file in the same folder and a rename: a kill
    leaves the old file or the new one, never a truncated one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            torch.save(obj, handle)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    r"""Read and validate an encoder checkpoint without building the module.

    Args:
        path (str or os.PathLike): The checkpoint file.

    Returns:
        dict: ``{"state_dict": {...}, "meta": {"class": ..., "config": ..., ...}}``.

    Raises:
        FileNotFoundError: if :obj:`path` does not exist.
        ValueError: if it is a folder, not a loadable torch file, or not an encoder
            checkpoint; the message names the path.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"encoder checkpoint '{path}' does not exist")
    if path.is_dir():
        raise ValueError(f"encoder checkpoint '{path}' is a directory, not a file")
    try:
        checkpoint = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # torch.load raises many types on garbage or truncated files
        raise ValueError(
            f"encoder checkpoint '{path}' is not a loadable torch file "
            f"(truncated, corrupt, or holding pickled objects): {type(err).__name__}: {err}"
        ) from err
    problem = None
    if not isinstance(checkpoint, dict):
        problem = f"it holds a {type(checkpoint).__name__}, not a dict"
    elif not {"state_dict", "meta"} <= set(checkpoint):
        problem = f"its keys are {sorted(map(str, checkpoint))}, expected 'state_dict' and 'meta'"
    elif not isinstance(checkpoint["state_dict"], dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor)
        for k, v in checkpoint["state_dict"].items()
    ):
        problem = "its 'state_dict' is not a dict of tensors"
    elif not isinstance(checkpoint["meta"], dict):
        problem = "its 'meta' is not a dict"
    elif not isinstance(checkpoint["meta"].get("class"), str):
        problem = "its meta has no 'class' name"
    elif not isinstance(checkpoint["meta"].get("config"), dict):
        problem = "its meta has no 'config' dict"
    if problem is not None:
        raise ValueError(f"'{path}' is not an sir_pyg encoder checkpoint: {problem}")
    return checkpoint


def load_encoder(
    path: str | os.PathLike[str], expected_class: str | type[nn.Module] | None = None
) -> nn.Module:
    r"""Load a frozen encoder saved by :func:`save_encoder`.

    The module is rebuilt from the class name and config in the checkpoint (a class in
    :obj:`ENCODER_REGISTRY`), its weights are loaded with ``strict=True`` and it comes back on
    the CPU in ``eval()`` mode with every parameter's ``requires_grad`` off. Calling
    ``.train()`` on a parent module switches it back to training mode (BatchNorm would then
    use batch statistics and update its running ones): call ``.eval()`` on it again, or
    compute the features once in a transform.

    Args:
        path (str or os.PathLike): The checkpoint file.
        expected_class (str or type, optional): Refuse a checkpoint of any other class, e.g.
            ``"ResNet8"`` or :class:`~sir_pyg.encoders.ResNet8`. (default: :obj:`None`)

    Returns:
        torch.nn.Module: The frozen encoder.

    Raises:
        FileNotFoundError: if :obj:`path` does not exist.
        ValueError: if the file is not an encoder checkpoint, holds another class than
            :obj:`expected_class` or an unknown one, or its weights do not fit the class; the
            message names the path and the problem.
    """
    checkpoint = read_checkpoint(path)
    meta = checkpoint["meta"]
    name = meta["class"]
    if expected_class is not None:
        expected = expected_class if isinstance(expected_class, str) else expected_class.__name__
        if name != expected:
            raise ValueError(f"encoder checkpoint '{path}' holds a {name}, expected {expected}")
    if name not in ENCODER_REGISTRY and name in _LAZY_CLASSES:
        importlib.import_module(_LAZY_CLASSES[name])
    if name not in ENCODER_REGISTRY:
        known = ", ".join(sorted({*ENCODER_REGISTRY, *_LAZY_CLASSES}))
        raise ValueError(
            f"encoder checkpoint '{path}' names an unknown encoder class {name!r} (known: {known})"
        )
    try:
        module = build_module({"class": name, "config": meta["config"]})
    except ValueError as err:
        raise ValueError(f"encoder checkpoint '{path}': {err}") from err
    try:
        module.load_state_dict(checkpoint["state_dict"], strict=True)
    except RuntimeError as err:
        raise ValueError(
            f"encoder checkpoint '{path}': its state_dict does not fit {name}: {err}"
        ) from err
    module.eval()
    module.requires_grad_(False)
    return module
