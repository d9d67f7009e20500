"""Text encoders by name: ``make_text_encoder("minilm" | "clip" | "hashing", **kwargs)``."""

from __future__ import annotations

from typing import Any

from sir_pyg.text.base import TextEncoder
from sir_pyg.text.clip import ClipTextEncoder
from sir_pyg.text.hashing import HashingTextEncoder
from sir_pyg.text.minilm import MiniLMTextEncoder

__all__ = ["TEXT_ENCODERS", "available_text_encoders", "make_text_encoder"]

#: Registry name -> encoder class. The classes import their optional dependencies
#: (sentence-transformers, open_clip) only when constructed.
TEXT_ENCODERS: dict[str, type[TextEncoder]] = {
    "minilm": MiniLMTextEncoder,
    "clip": ClipTextEncoder,
    "hashing": HashingTextEncoder,
}


def available_text_encoders() -> list[str]:
    """Registered encoder names, sorted."""
    return sorted(TEXT_ENCODERS)


def make_text_encoder(name: str, **kwargs: Any) -> TextEncoder:
    """Build a text encoder by registry name (case-insensitive).

    Args:
        name: ``"minilm"`` (:class:`~sir_pyg.text.minilm.MiniLMTextEncoder`, 384-d),
            ``"clip"`` (:class:`~sir_pyg.text.clip.ClipTextEncoder`, 512-d for ViT-B-32) or
            ``"hashing"`` (:class:`~sir_pyg.text.hashing.HashingTextEncoder`, no semantics).
        **kwargs: passed to the encoder's constructor.

    Raises:
        ValueError: unknown ``name`` (the message lists the choices).
        ImportError: the encoder's optional dependencies are not installed.
    """
    key = name.strip().lower() if isinstance(name, str) else name
    if key not in TEXT_ENCODERS:
        raise ValueError(
            f"unknown text encoder {name!r}; choose one of: {', '.join(available_text_encoders())}"
        )
    return TEXT_ENCODERS[key](**kwargs)
