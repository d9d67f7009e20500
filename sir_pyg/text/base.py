"""Text-encoder interface and the per-dataset instruction-embedding cache.

A :class:`TextEncoder` turns language instructions into fixed-size goal embeddings
(``goal [1, G]`` in the scene-graph schema, see :mod:`sir_pyg.constants`). Encoders are
frozen, inference-only feature extractors, so :class:`TextEncoder` is a plain class and
*not* a :class:`torch.nn.Module`: putting one on a LightningModule does not add its
weights to the policy's parameters, optimiser or checkpoints. Datasets embed each distinct
instruction once with :class:`EmbeddingCache` and store the table with their processed
data; training then never runs a language model.
"""

from __future__ import annotations

import abc
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import torch

__all__ = ["EmbeddingCache", "TextEncoder", "check_texts"]


def check_texts(texts: Sequence[str]) -> list[str]:
    """Validate a batch of instructions and return it as a list.

    A bare ``str`` is rejected (it is a ``Sequence[str]`` of characters, a classic bug).

    Raises:
        TypeError: ``texts`` is a ``str`` or holds something that is not a ``str``.
    """
    if isinstance(texts, str):
        raise TypeError("texts must be a sequence of strings, not a single str; wrap it in [...]")
    out = list(texts)
    for i, text in enumerate(out):
        if not isinstance(text, str):
            raise TypeError(f"texts[{i}] is {type(text).__name__}, expected str")
    return out


class TextEncoder(abc.ABC):
    """Frozen sentence encoder: ``encode(texts) -> [len(texts), dim]`` float32 on the CPU.

    Contract for subclasses:

    * :attr:`name` identifies the embedding space (model, weights and options such as
      normalisation): two encoders with the same name give the same embeddings, up to
      float rounding. :class:`EmbeddingCache` uses it to refuse mixing spaces.
    * :attr:`dim` is the embedding size.
    * :meth:`encode` is deterministic (eval mode, no dropout, no sampling), batched
      internally, and a text's embedding does not depend on the other texts in the batch
      (up to float rounding from padding). It returns a detached, contiguous float32 CPU
      tensor, ready to be stored with processed data; an empty input gives ``[0, dim]``.

    Subclasses implement :meth:`_encode` on an already validated, non-empty list.
    """

    #: Identifier of the embedding space, e.g. ``"minilm/all-MiniLM-L6-v2"``.
    name: str
    #: Embedding size.
    dim: int

    def encode(self, texts: Sequence[str]) -> torch.Tensor:
        """Embed ``texts``; returns a float32 CPU tensor of shape ``[len(texts), dim]``."""
        items = check_texts(texts)
        if not items:
            return torch.zeros(0, self.dim, dtype=torch.float32)
        out = self._encode(items)
        out = out.detach().to(device="cpu", dtype=torch.float32).contiguous()
        if out.is_inference():  # inference-mode tensors refuse later in-place updates
            out = out.clone()
        if out.shape != (len(items), self.dim):
            raise RuntimeError(
                f"{type(self).__name__} returned shape {tuple(out.shape)}, "
                f"expected {(len(items), self.dim)}"
            )
        return out

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        """Alias of :meth:`encode`."""
        return self.encode(texts)

    @abc.abstractmethod
    def _encode(self, texts: list[str]) -> torch.Tensor:
        """Embed a validated, non-empty list; any device/dtype, shape ``[len(texts), dim]``."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, dim={self.dim})"


class EmbeddingCache:
    """Embeds each distinct instruction once and keeps an ordered ``text -> row`` table.

    Rows are kept in first-seen order. New strings are embedded together in one batched
    :meth:`TextEncoder.encode` call; strings already in the table are never re-encoded.

    Typical dataset use::

        cache = EmbeddingCache(encoder)
        goals = cache.lookup([demo.lang for demo in demos])   # [num_demos, dim]
        torch.save(cache.state_dict(), processed_dir / "lang.pt")
        ...
        state = torch.load(processed_dir / "lang.pt", weights_only=True)
        cache = EmbeddingCache.from_state_dict(state)
        data.goal = cache[instruction].unsqueeze(0)            # goal [1, dim]

    Args:
        encoder: the encoder used for strings not in the table. ``None`` gives a read-only
            cache (e.g. one restored from disk without loading the language model):
            looking up a missing string then raises ``KeyError``.
        name: embedding-space name, required only when ``encoder`` is ``None``.
        dim: embedding size, required only when ``encoder`` is ``None``.
    """

    def __init__(
        self,
        encoder: TextEncoder | None,
        *,
        name: str | None = None,
        dim: int | None = None,
    ) -> None:
        if encoder is not None:
            if name is not None and name != encoder.name:
                raise ValueError(f"name {name!r} does not match encoder.name {encoder.name!r}")
            if dim is not None and dim != encoder.dim:
                raise ValueError(f"dim {dim} does not match encoder.dim {encoder.dim}")
            name, dim = encoder.name, encoder.dim
        elif name is None or dim is None:
            raise ValueError("EmbeddingCache without an encoder needs name and dim")
        self.encoder = encoder
        self.name: str = name
        self.dim: int = int(dim)
        self._index: dict[str, int] = {}
        self._rows: list[torch.Tensor] = []
        self._table: torch.Tensor | None = torch.zeros(0, self.dim)

    # --- building ---------------------------------------------------------------------
    def add(self, texts: Iterable[str]) -> int:
        """Embed the strings of ``texts`` not yet in the table; returns how many were new."""
        items = check_texts(list(texts))
        new = [t for t in dict.fromkeys(items) if t not in self._index]
        if not new:
            return 0
        if self.encoder is None:
            raise KeyError(f"read-only EmbeddingCache has no embedding for {new[0]!r}")
        emb = self.encoder.encode(new)
        for text, row in zip(new, emb):
            self._index[text] = len(self._rows)
            self._rows.append(row)
        self._table = None
        return len(new)

    # --- reading ----------------------------------------------------------------------
    @property
    def texts(self) -> list[str]:
        """The cached strings, in row order (first seen first)."""
        return list(self._index)

    @property
    def table(self) -> torch.Tensor:
        """All embeddings, ``[len(self), dim]`` float32, row ``i`` for ``self.texts[i]``."""
        if self._table is None:
            self._table = (
                torch.stack(self._rows) if self._rows else torch.zeros(0, self.dim)
            ).contiguous()
        return self._table

    def indices(self, texts: Sequence[str]) -> torch.Tensor:
        """Row index of every string in ``texts`` (``[len(texts)]`` long), embedding new ones."""
        items = check_texts(texts)
        self.add(items)
        return torch.tensor([self._index[t] for t in items], dtype=torch.long)

    def lookup(self, texts: Sequence[str]) -> torch.Tensor:
        """Embeddings of ``texts`` in input order (``[len(texts), dim]``), embedding new ones."""
        idx = self.indices(texts)  # first: it may grow the table
        return self.table[idx]

    def __getitem__(self, text: str) -> torch.Tensor:
        """Embedding of one string (``[dim]``), embedding it first if needed."""
        if not isinstance(text, str):
            raise TypeError(f"key must be str, got {type(text).__name__}")
        self.add([text])
        return self.table[self._index[text]]

    def __contains__(self, text: object) -> bool:
        return text in self._index

    def __len__(self) -> int:
        return len(self._index)

    def to_dict(self) -> dict[str, torch.Tensor]:
        """``{text: embedding [dim]}`` in row order."""
        table = self.table
        return {text: table[i] for text, i in self._index.items()}

    # --- persistence ------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Plain, ``torch.save``-able state: ``name``, ``dim``, ``texts``, ``embeddings``."""
        return {
            "name": self.name,
            "dim": self.dim,
            "texts": self.texts,
            "embeddings": self.table.clone(),
        }

    @classmethod
    def from_state_dict(
        cls, state: Mapping[str, Any], encoder: TextEncoder | None = None
    ) -> EmbeddingCache:
        """Restore a cache saved with :meth:`state_dict`.

        Args:
            state: the saved state.
            encoder: optional encoder for strings missing from the table; its ``name`` and
                ``dim`` must match the saved ones.

        Raises:
            ValueError: the state is inconsistent or ``encoder`` embeds into another space.
        """
        name, dim = str(state["name"]), int(state["dim"])
        texts = check_texts(state["texts"])
        emb = torch.as_tensor(state["embeddings"], dtype=torch.float32)
        if emb.shape != (len(texts), dim):
            raise ValueError(
                f"embeddings have shape {tuple(emb.shape)}, expected {(len(texts), dim)}"
            )
        if len(set(texts)) != len(texts):
            raise ValueError("texts in the saved state are not distinct")
        if encoder is not None and (encoder.name != name or encoder.dim != dim):
            raise ValueError(
                f"cache was built with {name!r} (dim {dim}); encoder is "
                f"{encoder.name!r} (dim {encoder.dim})"
            )
        cache = cls(encoder, name=name, dim=dim)
        cache._index = {t: i for i, t in enumerate(texts)}
        cache._rows = list(emb.unbind(0))
        cache._table = emb.contiguous()
        return cache

    def __repr__(self) -> str:
        return f"EmbeddingCache(name={self.name!r}, dim={self.dim}, size={len(self)})"
