"""Dependency-free hashing text encoder for tiny tests and CPU smoke runs.

It carries **no semantics**: "pick up the block" and "lift the cube" are as far apart as
any two unrelated strings; only shared words and character n-grams make embeddings close.
Use :class:`~sir_pyg.text.minilm.MiniLMTextEncoder` or
:class:`~sir_pyg.text.clip.ClipTextEncoder` for real training.
"""

from __future__ import annotations

import hashlib

import torch

from sir_pyg.text.base import TextEncoder

__all__ = ["HashingTextEncoder"]


def _hash64(feature: str) -> int:
    """Stable 64-bit hash (Python's ``hash`` is salted per process)."""
    return int.from_bytes(
        hashlib.blake2b(feature.encode("utf-8"), digest_size=8).digest(), "little"
    )


class HashingTextEncoder(TextEncoder):
    """Signed feature hashing of words and character n-grams, L2-normalised.

    The embedding of a string is the normalised sum of

    * signed one-hot buckets (``dim`` buckets, sign and bucket from a stable blake2b hash)
      for every whitespace-separated word and every character ``ngram``-gram of the
      string padded with ``"<"`` / ``">"`` (case and punctuation are kept), scaled to unit
      norm, and
    * ``identity_weight`` times a dense pseudo-random unit vector derived from a hash of the
      whole string, so that distinct strings (even anagrams or word permutations) get
      distinct embeddings and the empty string is not the zero vector.

    It is deterministic across processes and platforms, needs only the standard library
    and torch, and encodes thousands of strings per second.

    Args:
        dim: embedding size (number of hash buckets), at least 2.
        ngram: character n-gram length, at least 1.
        identity_weight: weight of the whole-string vector, > 0.
    """

    def __init__(self, dim: int = 64, ngram: int = 3, identity_weight: float = 0.25) -> None:
        if dim < 2:
            raise ValueError(f"dim must be >= 2, got {dim}")
        if ngram < 1:
            raise ValueError(f"ngram must be >= 1, got {ngram}")
        if not identity_weight > 0:
            raise ValueError(f"identity_weight must be > 0, got {identity_weight}")
        self.dim = int(dim)
        self.ngram = int(ngram)
        self.identity_weight = float(identity_weight)
        self.name = f"hashing/d{self.dim}/n{self.ngram}/w{self.identity_weight:g}"

    def _features(self, text: str) -> list[str]:
        padded = f"<{text}>"
        n = self.ngram
        grams = [f"c:{padded[i : i + n]}" for i in range(max(len(padded) - n + 1, 0))]
        return grams + [f"w:{word}" for word in text.split()]

    def _identity(self, text: str) -> torch.Tensor:
        digest = hashlib.shake_256(f"s:{text}".encode()).digest(self.dim)
        vec = torch.frombuffer(bytearray(digest), dtype=torch.uint8).to(torch.float32) - 127.5
        norm = vec.norm()
        if norm == 0:  # pragma: no cover - needs every byte to be 127.5, impossible
            vec[0], norm = 1.0, torch.tensor(1.0)
        return vec / norm

    def _encode_one(self, text: str) -> torch.Tensor:
        vec = torch.zeros(self.dim, dtype=torch.float32)
        feats = self._features(text)
        if feats:
            hashes = [_hash64(f) for f in feats]
            buckets = torch.tensor([h % self.dim for h in hashes], dtype=torch.long)
            signs = torch.tensor([1.0 if (h >> 63) & 1 else -1.0 for h in hashes])
            vec.index_add_(0, buckets, signs)
            norm = vec.norm()
            if norm > 0:
                vec /= norm
        vec += self.identity_weight * self._identity(text)
        return vec / vec.norm().clamp_min(1e-12)

    def _encode(self, texts: list[str]) -> torch.Tensor:
        return torch.stack([self._encode_one(t) for t in texts])
