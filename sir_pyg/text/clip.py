"""CLIP text tower (open_clip) as a goal encoder, 512-d for ViT-B-32.

``pretrained="openai"`` (or any open_clip tag / checkpoint path) loads weights through
open_clip's own download and cache (Hugging Face Hub), which needs internet the first
time. ``pretrained=None`` builds the same architecture and the real tokenizer with random,
seeded weights: no download, reproducible, for tests and pipeline checks only (its
embeddings carry no meaning). Install with ``pip install 'sir_pyg[clip]'``.
"""

from __future__ import annotations

from typing import Any

import torch

from sir_pyg.text.base import TextEncoder

__all__ = ["ClipTextEncoder"]

_INSTALL_HINT = "pip install 'sir_pyg[clip]'"


def _import_open_clip() -> Any:
    try:
        import open_clip
    except ImportError as exc:
        raise ImportError(
            f"ClipTextEncoder needs the package 'open_clip_torch': {_INSTALL_HINT}"
        ) from exc
    return open_clip


class ClipTextEncoder(TextEncoder):
    """open_clip ``encode_text`` of a CLIP model; only the text tower is kept in memory.

    Args:
        model_name: open_clip architecture, e.g. ``"ViT-B-32"`` (512-d).
        pretrained: open_clip pretrained tag (``"openai"``, ``"laion2b_s34b_b79k"``, ...) or
            a checkpoint path; ``None`` for random weights (seeded by ``seed``). For tags
            trained with QuickGELU (``openai`` among them) the activation is switched to
            match, as ``"<model>-quickgelu"`` would.
        device: torch device for the model; outputs are always returned on the CPU.
        normalize: L2-normalise the embeddings (CLIP similarities are cosine similarities).
        batch_size: texts per forward pass.
        seed: seed of the random initialisation when ``pretrained`` is ``None`` (the global
            RNG state is left untouched).
        cache_dir: where open_clip caches downloaded weights (its default when ``None``).

    Raises:
        ImportError: ``open_clip_torch`` is missing (the message names
            ``pip install 'sir_pyg[clip]'``).
        RuntimeError: the pretrained weights cannot be loaded (e.g. no internet).
    """

    def __init__(
        self,
        model_name: str = "ViT-B-32",
        pretrained: str | None = "openai",
        device: str = "cpu",
        normalize: bool = True,
        batch_size: int = 256,
        seed: int = 0,
        cache_dir: str | None = None,
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        open_clip = _import_open_clip()
        kwargs: dict[str, Any] = {"device": "cpu"}
        if cache_dir is not None:
            kwargs["cache_dir"] = cache_dir
        if pretrained is not None:
            get_tag_cfg = getattr(open_clip, "get_pretrained_cfg", None)
            tag_cfg = (get_tag_cfg(model_name, pretrained) if get_tag_cfg else None) or {}
            model_cfg = open_clip.get_model_config(model_name) or {}
            if tag_cfg.get("quick_gelu", False) and not model_cfg.get("quick_gelu", False):
                kwargs["force_quick_gelu"] = True
            try:
                model = open_clip.create_model(model_name, pretrained=pretrained, **kwargs)
            except Exception as exc:
                raise RuntimeError(
                    f"could not load open_clip weights {model_name!r} / {pretrained!r} (open_clip "
                    "downloads them on first use, which needs internet, into cache_dir or the "
                    f"Hugging Face cache; pretrained=None gives random weights): {exc}"
                ) from exc
        else:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                model = open_clip.create_model(model_name, pretrained=None, **kwargs)
        if isinstance(getattr(model, "visual", None), torch.nn.Module):
            model.visual = None  # text-only: drop the image tower (~88M params for ViT-B-32)
        model = model.to(device).eval()
        for param in model.parameters():
            param.requires_grad_(False)
        self._model = model
        tok_kwargs = {} if cache_dir is None else {"cache_dir": cache_dir}
        self._tokenizer = open_clip.get_tokenizer(model_name, **tok_kwargs)
        self.model_name = model_name
        self.pretrained = pretrained
        self.device = str(device)
        self.normalize = bool(normalize)
        self.batch_size = int(batch_size)
        embed_dim = (open_clip.get_model_config(model_name) or {}).get("embed_dim")
        self.dim = int(embed_dim) if embed_dim else int(self._forward([""]).shape[-1])
        weights = pretrained if pretrained is not None else f"random-seed{seed}"
        self.name = f"clip/{model_name}/{weights}" + ("" if normalize else "/unnormalized")

    def _forward(self, texts: list[str]) -> torch.Tensor:
        tokens = self._tokenizer(texts).to(self.device)
        return self._model.encode_text(tokens, normalize=self.normalize)

    def _encode(self, texts: list[str]) -> torch.Tensor:
        chunks = []
        with torch.no_grad():
            for start in range(0, len(texts), self.batch_size):
                chunks.append(self._forward(texts[start : start + self.batch_size]).float().cpu())
        return torch.cat(chunks)
