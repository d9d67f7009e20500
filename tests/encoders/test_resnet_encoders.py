"""The crop encoders :class:`sir_pyg.encoders.ResNet8` and
:class:`sir_pyg.encoders.ResNet18Encoder`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from torch import nn
from torchvision.models import ResNet18_Weights
from torchvision.models.resnet import BasicBlock

from sir_pyg.encoders import ResNet8, ResNet18Encoder
from sir_pyg.encoders import resnet18 as resnet18_module
from sir_pyg.encoders.resnet18 import IMAGENET_MEAN, IMAGENET_STD

ATOL = 1e-5


def crops(batch: int, size: int = 64, seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, 3, size, size, generator=torch.Generator().manual_seed(seed))


def test_resnet8_shapes_and_structure() -> None:
    torch.manual_seed(0)
    enc = ResNet8().eval()
    z = enc(crops(4))
    assert z.shape == (4, 37) and z.dtype == torch.float32
    blocks = [m for m in enc.modules() if isinstance(m, BasicBlock)]
    assert len(blocks) == 3
    # stem + 2 convs per block + fc = 8 weight layers (1x1 shortcut convs not counted).
    convs3 = [m for m in enc.modules() if isinstance(m, nn.Conv2d) and m.kernel_size == (3, 3)]
    linears = [m for m in enc.modules() if isinstance(m, nn.Linear)]
    assert len(convs3) + len(linears) == 8
    assert enc.fc.in_features == 128
    # Any crop size works (global pooling); other channels and widths too.
    assert enc(crops(2, size=40)).shape == (2, 37)
    small = ResNet8(in_channels=1, embedding_dim=5, widths=(4, 8), stem_stride=1).eval()
    assert small(torch.rand(2, 1, 16, 16)).shape == (2, 5)
    assert small.config() == {
        "in_channels": 1,
        "embedding_dim": 5,
        "widths": [4, 8],
        "stem_stride": 1,
        "stem_pool": True,
    }
    assert repr(small) == (
        "ResNet8(in_channels=1, embedding_dim=5, widths=(4, 8), stem_stride=1, stem_pool=True)"
    )
    assert enc.double()(crops(2).double()).dtype == torch.float64


def test_resnet8_stem_pool_sees_a_quarter_of_the_crop() -> None:
    torch.manual_seed(0)
    pooled, cifar = ResNet8().eval(), ResNet8(stem_pool=False).eval()
    x = crops(2)
    # Stage resolutions for a 64x64 crop: 16/8/4 with the pool, 32/16/8 without.
    sizes = [tuple(stage(pooled.stem(x)).shape[-2:]) for stage in pooled.stages[:1]]
    assert sizes == [(16, 16)] and pooled.stages(pooled.stem(x)).shape[-2:] == (4, 4)
    assert cifar.stages(cifar.stem(x)).shape[-2:] == (8, 8)
    # Same parameters either way (the pool has none): the weights of one fit the other.
    assert pooled.state_dict().keys() == cifar.state_dict().keys()
    cifar.load_state_dict(pooled.state_dict())
    with torch.no_grad():
        assert not torch.allclose(pooled(x), cifar(x))
    with pytest.raises(ValueError, match="`stem_pool` must be a bool, got 1"):
        ResNet8(stem_pool=1)  # type: ignore[arg-type]


def test_resnet8_checkpoint_without_stem_pool_loads_without_pool(tmp_path: Path) -> None:
    # Checkpoints written before `stem_pool` existed have no such key and no pool.
    from sir_pyg.encoders import load_encoder, save_encoder

    torch.manual_seed(0)
    old = ResNet8(stem_pool=False).eval()
    path = save_encoder(old, tmp_path / "old.pt")
    checkpoint = torch.load(path, weights_only=True)
    del checkpoint["meta"]["config"]["stem_pool"]
    torch.save(checkpoint, path)
    loaded = load_encoder(path, expected_class=ResNet8)
    assert loaded.stem_pool is False  # type: ignore[union-attr]
    x = crops(3)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), old(x), atol=0.0, rtol=0.0)
    # And a new checkpoint keeps its pool.
    new = load_encoder(save_encoder(ResNet8().eval(), tmp_path / "new.pt"))
    assert new.stem_pool is True  # type: ignore[union-attr]


@pytest.mark.parametrize("make", [ResNet8, ResNet18Encoder], ids=["resnet8", "resnet18"])
def test_batch_independent_in_eval_mode(make: Callable[[], nn.Module]) -> None:
    torch.manual_seed(0)
    enc = make().eval()
    x = crops(4, seed=1)
    with torch.no_grad():
        full = enc(x)
        for i in range(4):
            torch.testing.assert_close(enc(x[i : i + 1]), full[i : i + 1], atol=ATOL, rtol=1e-4)


def test_resnet18_shapes_and_config() -> None:
    torch.manual_seed(0)
    enc = ResNet18Encoder().eval()
    z = enc(crops(2))
    assert z.shape == (2, 256) and z.dtype == torch.float32
    assert isinstance(enc.backbone.fc, nn.Linear)
    assert (enc.backbone.fc.in_features, enc.backbone.fc.out_features) == (512, 256)
    assert enc.config() == {"embedding_dim": 256, "pretrained": False, "normalize": False}
    assert "mean" not in enc.state_dict() and "backbone.conv1.weight" in enc.state_dict()
    assert repr(enc) == "ResNet18Encoder(embedding_dim=256, pretrained=False, normalize=False)"
    assert ResNet18Encoder(embedding_dim=37).eval()(crops(1)).shape == (1, 37)


def test_resnet18_normalize_standardises_inputs() -> None:
    torch.manual_seed(0)
    plain = ResNet18Encoder().eval()
    norm = ResNet18Encoder(normalize=True).eval()
    norm.load_state_dict(plain.state_dict())
    x = crops(2)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        torch.testing.assert_close(norm(x), plain.backbone((x - mean) / std))


def test_resnet18_pretrained_asks_torchvision_for_imagenet_weights(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # No internet in tests: check the call, not the download.
    seen = {}
    real = resnet18_module.resnet18

    def fake_resnet18(weights: object = None) -> nn.Module:
        seen["weights"] = weights
        return real(weights=None)

    monkeypatch.setattr(resnet18_module, "resnet18", fake_resnet18)
    enc = ResNet18Encoder(pretrained=True)
    assert seen["weights"] is ResNet18_Weights.DEFAULT
    assert enc.normalize is True and enc.pretrained is True
    # Rebuilding from the config must not download again.
    assert enc.config() == {"embedding_dim": 256, "pretrained": False, "normalize": True}


@pytest.mark.parametrize("enc", [ResNet8(), ResNet18Encoder()], ids=["resnet8", "resnet18"])
def test_crop_validation(enc: nn.Module) -> None:
    with pytest.raises(ValueError, match="`crops` must have shape"):
        enc(torch.rand(2, 4, 64, 64))
    with pytest.raises(ValueError, match="`crops` must have shape"):
        enc(torch.rand(3, 64, 64))
    with pytest.raises(ValueError, match="floating-point"):
        enc(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(
        ValueError, match=r"`crops` must be in \[0, 1\].*got values in \[255, 255\]"
    ):
        enc(torch.full((1, 3, 64, 64), 255.0))
    with pytest.raises(ValueError, match=r"`crops` must be in \[0, 1\]"):
        enc(torch.full((1, 3, 64, 64), -0.5))
    enc.eval()(torch.full((1, 3, 64, 64), 1.0 + 1e-6))  # interpolation round-off is accepted
    with pytest.raises(ValueError, match="non-finite"):
        enc(torch.full((1, 3, 64, 64), float("nan")))


def test_constructor_validation() -> None:
    with pytest.raises(ValueError, match="`widths` must be a non-empty"):
        ResNet8(widths=())
    with pytest.raises(ValueError, match=r"`widths\[1\]` must be a positive int"):
        ResNet8(widths=(8, 0))
    with pytest.raises(ValueError, match="`embedding_dim` must be a positive int"):
        ResNet18Encoder(embedding_dim=True)
    with pytest.raises(ValueError, match="`pretrained` must be a bool"):
        ResNet18Encoder(pretrained="yes")  # type: ignore[arg-type]
