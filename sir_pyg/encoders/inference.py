"""Inference copies of the frozen crop encoders: Conv2d + BatchNorm2d folded, channels-last.

The node-feature encoders run frozen, in ``eval()`` mode, inside the scene-graph transforms
(dataset cache builds and every control step). Folding each BatchNorm into the convolution
before it (:func:`torch.nn.utils.fusion.fuse_conv_bn_eval`) and storing the weights
channels-last lets oneDNN run the convolutions without the separate normalisation passes:
about 1.5× faster for a ResNet8 over the 16 crops of a control step (channels-last alone,
without the folding, gains nothing). The outputs equal the original module's up to float
rounding (tested).

On CPUs with native bfloat16 matrix units (Intel AMX-BF16 or AVX512-BF16), an inference
copy in ``bfloat16`` (:func:`resolve_precision` ``"auto"``) is about 3× faster again (a
ResNet8 over 16 crops on AMX), with embeddings within 0.3 % (relative L2) of the float32
ones. Elsewhere bfloat16 is emulated and slower, so ``"auto"`` keeps float32.
"""

from __future__ import annotations

import copy
import itertools

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval
from torchvision.models.resnet import BasicBlock, Bottleneck, ResNet

__all__ = [
    "ENCODER_PRECISIONS",
    "fold_batch_norms",
    "for_inference",
    "native_bfloat16",
    "resolve_precision",
]

#: Accepted values of an encoder precision setting.
ENCODER_PRECISIONS = ("auto", "float32", "bfloat16")

#: (conv, norm) attribute pairs of torchvision's ResNet modules, in call order.
_PAIRS: dict[type[nn.Module], tuple[tuple[str, str], ...]] = {
    ResNet: (("conv1", "bn1"),),
    BasicBlock: (("conv1", "bn1"), ("conv2", "bn2")),
    Bottleneck: (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3")),
}


def _foldable(conv: nn.Module, norm: nn.Module) -> bool:
    return (
        type(conv) is nn.Conv2d
        and isinstance(norm, nn.BatchNorm2d)
        and norm.track_running_stats
        and norm.running_mean is not None
    )


def fold_batch_norms(module: nn.Module) -> nn.Module:
    """Fold, in place, every BatchNorm2d that directly follows a Conv2d — adjacent entries
    of an ``nn.Sequential`` and the conv/bn pairs of torchvision's ResNet, BasicBlock and
    Bottleneck — into that convolution; the norm becomes ``nn.Identity``. ``module`` must
    be in ``eval()`` mode (running statistics are used). Returns ``module``.

    Raises:
        ValueError: when ``module`` is in training mode.
    """
    if module.training:
        raise ValueError("fold_batch_norms needs a module in eval() mode")
    for parent in module.modules():
        if isinstance(parent, nn.Sequential):
            children = list(parent.named_children())
            for (name, conv), (norm_name, norm) in itertools.pairwise(children):
                if _foldable(conv, norm):
                    setattr(parent, name, fuse_conv_bn_eval(conv, norm))  # type: ignore[type-var,arg-type]
                    setattr(parent, norm_name, nn.Identity())
        for kind, pairs in _PAIRS.items():
            if isinstance(parent, kind):
                for conv_name, norm_name in pairs:
                    conv, norm = getattr(parent, conv_name), getattr(parent, norm_name)
                    if _foldable(conv, norm):
                        setattr(parent, conv_name, fuse_conv_bn_eval(conv, norm))
                        setattr(parent, norm_name, nn.Identity())
    return module


def native_bfloat16() -> bool:
    """Whether this CPU computes bfloat16 matrix products natively (AMX-BF16 or
    AVX512-BF16); elsewhere oneDNN emulates bfloat16 and float32 is faster."""
    try:
        caps = torch.cpu.get_capabilities()
    except (AttributeError, RuntimeError):  # older torch: no capability report
        return False
    return bool(caps.get("amx_bf16") or caps.get("avx512_bf16"))


def resolve_precision(precision: str) -> torch.dtype:
    """The dtype of an encoder precision setting: ``"float32"``, ``"bfloat16"``, or
    ``"auto"`` (``bfloat16`` where :func:`native_bfloat16`, else ``float32``).

    Raises:
        ValueError: for any other value.
    """
    if precision == "float32":
        return torch.float32
    if precision == "bfloat16":
        return torch.bfloat16
    if precision == "auto":
        return torch.bfloat16 if native_bfloat16() else torch.float32
    raise ValueError(f"encoder precision must be one of {ENCODER_PRECISIONS}, got {precision!r}")


def for_inference(encoder: nn.Module, dtype: torch.dtype = torch.float32) -> nn.Module:
    """A frozen inference copy of an image encoder: deep copy, ``eval()``, no gradients,
    BatchNorms folded (:func:`fold_batch_norms`), weights channels-last, parameters in
    ``dtype`` (feed it inputs of that dtype). ``encoder`` is not changed. Feed it
    ``[B, C, H, W]`` inputs (channels-last inputs avoid a conversion)."""
    if not dtype.is_floating_point:
        raise ValueError(f"for_inference needs a floating-point dtype, got {dtype}")
    out = copy.deepcopy(encoder).eval().requires_grad_(False)
    fold_batch_norms(out)
    return out.to(memory_format=torch.channels_last).to(dtype)
