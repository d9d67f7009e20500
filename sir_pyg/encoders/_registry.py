"""The registry of encoder classes that a checkpoint can name, and spec (de)serialisation.

A *spec* is ``{"class": name, "config": module.config()}``; :func:`build_module` turns it back
into a module with fresh parameters (the checkpoint's ``state_dict`` fills them in).
"""

from __future__ import annotations

from typing import Any, TypeVar

from torch import nn

__all__ = ["ENCODER_REGISTRY", "build_module", "module_spec", "register_encoder"]

ENCODER_REGISTRY: dict[str, type[nn.Module]] = {}

M = TypeVar("M", bound=type[nn.Module])


def register_encoder(cls: M) -> M:
    r"""Class decorator: make :obj:`cls` loadable by :func:`~sir_pyg.encoders.load_encoder`.

    The class must have a ``config() -> dict`` method returning its constructor arguments
    (plain Python values only: they are stored in the checkpoint and read back with
    ``weights_only=True``) and may define a ``from_config(config)`` classmethod (default
    ``cls(**config)``). Registering a second, different class under the same name raises.
    """
    name = cls.__name__
    known = ENCODER_REGISTRY.get(name)
    if known is not None and known is not cls:
        raise ValueError(
            f"an encoder class named {name!r} is already registered ({known.__module__})"
        )
    if not callable(getattr(cls, "config", None)):
        raise ValueError(f"{name} needs a `config() -> dict` method to be registered")
    ENCODER_REGISTRY[name] = cls
    return cls


def module_spec(module: nn.Module) -> dict[str, Any]:
    """Return ``{"class": name, "config": config}`` for a registered module."""
    name = type(module).__name__
    if ENCODER_REGISTRY.get(name) is not type(module):
        known = ", ".join(sorted(ENCODER_REGISTRY))
        raise ValueError(
            f"{name} is not a registered encoder class (known: {known}); "
            "decorate it with `register_encoder`"
        )
    config = module.config()  # type: ignore[operator]
    if not isinstance(config, dict):
        raise ValueError(f"{name}.config() must return a dict, got {type(config).__name__}")
    return {"class": name, "config": config}


def build_module(spec: object) -> nn.Module:
    """Rebuild a module from a spec; raises ``ValueError`` on an unknown class or bad config."""
    if not (isinstance(spec, dict) and isinstance(spec.get("class"), str)):
        raise ValueError(f"an encoder spec must be a dict with a 'class' name, got {spec!r}")
    name = spec["class"]
    config = spec.get("config", {})
    cls = ENCODER_REGISTRY.get(name)
    if cls is None:
        known = ", ".join(sorted(ENCODER_REGISTRY))
        raise ValueError(f"unknown encoder class {name!r} (known: {known})")
    if not isinstance(config, dict):
        raise ValueError(f"the config of {name} must be a dict, got {type(config).__name__}")
    from_config = getattr(cls, "from_config", None)
    try:
        return from_config(config) if callable(from_config) else cls(**config)
    except (TypeError, ValueError) as err:
        raise ValueError(f"cannot build {name} from config {config!r}: {err}") from err
