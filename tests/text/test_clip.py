"""Tests for sir_pyg.text.clip with random weights (pretrained=None): real tokenizer and model."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("open_clip")

from sir_pyg.text import ClipTextEncoder, EmbeddingCache, make_text_encoder

TEXTS = ["lift the red cube", "open the door", "open the door please", "", "a" * 500]


@pytest.fixture(scope="module")
def encoder() -> ClipTextEncoder:
    enc = make_text_encoder("clip", pretrained=None)
    assert isinstance(enc, ClipTextEncoder)
    return enc


def test_shape_dtype_norm(encoder: ClipTextEncoder) -> None:
    out = encoder.encode(TEXTS)
    assert out.shape == (len(TEXTS), 512)
    assert out.dtype == torch.float32 and out.device.type == "cpu"
    torch.testing.assert_close(out.norm(dim=1), torch.ones(len(TEXTS)))
    assert encoder.dim == 512 and encoder.name == "clip/ViT-B-32/random-seed0"


def test_deterministic_distinct_and_batch_independent(encoder: ClipTextEncoder) -> None:
    assert not encoder._model.training
    a = encoder.encode(TEXTS)
    assert torch.equal(a, encoder.encode(TEXTS))
    dist = torch.cdist(a, a)
    assert dist[~torch.eye(len(TEXTS), dtype=torch.bool)].min() > 1e-3
    one_by_one = torch.cat([encoder.encode([t]) for t in TEXTS])
    torch.testing.assert_close(a, one_by_one, atol=1e-5, rtol=1e-4)


def test_seeded_random_weights_reproducible_and_rng_untouched(
    encoder: ClipTextEncoder,
) -> None:
    state = torch.random.get_rng_state()
    small_batches = ClipTextEncoder(pretrained=None, batch_size=2, normalize=False)
    assert torch.equal(torch.random.get_rng_state(), state)
    raw = small_batches.encode(TEXTS)
    assert small_batches.name.endswith("/unnormalized")
    assert (raw.norm(dim=1) - 1).abs().min() > 1e-3
    unit = torch.nn.functional.normalize(raw, dim=1)
    torch.testing.assert_close(unit, encoder.encode(TEXTS), atol=1e-5, rtol=1e-4)


def test_text_tower_only(encoder: ClipTextEncoder) -> None:
    assert getattr(encoder._model, "visual", None) is None
    assert not any(p.requires_grad for p in encoder._model.parameters())


def test_cache_with_clip(encoder: ClipTextEncoder) -> None:
    cache = EmbeddingCache(encoder)
    out = cache.lookup(["open the door", "open the door"])
    assert out.shape == (2, 512) and len(cache) == 1
    assert torch.equal(out[0], out[1])
