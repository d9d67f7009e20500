"""Inference copies of the crop encoders: same outputs, no BatchNorm left, input untouched."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from sir_pyg.data.transforms import AddCropFeatures
from sir_pyg.encoders import PointNetEncoder, ResNet8, ResNet18Encoder, save_encoder
from sir_pyg.encoders.inference import fold_batch_norms, for_inference


def _trained_statistics(model: nn.Module) -> nn.Module:
    """Non-trivial running statistics and affine parameters, then eval()."""
    torch.manual_seed(0)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    return model.eval()


@pytest.mark.parametrize("make", [lambda: ResNet8(), lambda: ResNet18Encoder(16)])
def test_inference_copy_equals_the_encoder_and_folds_every_batch_norm(make) -> None:  # type: ignore[no-untyped-def]
    encoder = _trained_statistics(make())
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    fast = for_inference(encoder)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.modules())
    assert any(isinstance(m, nn.BatchNorm2d) for m in encoder.modules())  # original untouched
    for k, v in encoder.state_dict().items():
        assert torch.equal(v, before[k])
    assert not any(p.requires_grad for p in fast.parameters())
    x = torch.rand(6, 3, 64, 64)
    with torch.no_grad():
        want = encoder(x)
        torch.testing.assert_close(fast(x), want, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(
            fast(x.contiguous(memory_format=torch.channels_last)), want, atol=1e-5, rtol=1e-4
        )


def test_fold_needs_eval_mode_and_leaves_other_layers() -> None:
    with pytest.raises(ValueError, match=r"eval\(\) mode"):
        fold_batch_norms(ResNet8().train())
    # a norm that does not follow a conv stays
    seq = nn.Sequential(nn.Linear(4, 4), nn.BatchNorm1d(4)).eval()
    fold_batch_norms(seq)
    assert isinstance(seq[1], nn.BatchNorm1d)
    points = PointNetEncoder(embedding_dim=8).eval()
    fast = for_inference(points)
    x = torch.rand(3, 32, 3)
    with torch.no_grad():
        torch.testing.assert_close(fast(x), points(x))


def test_crop_transform_optimises_a_loaded_checkpoint_only(tmp_path: Path) -> None:
    encoder = _trained_statistics(ResNet8(embedding_dim=6, widths=(8, 8, 8)))
    path = save_encoder(encoder, tmp_path / "crop.pt")
    loaded = AddCropFeatures(str(path))
    assert not any(isinstance(m, nn.BatchNorm2d) for m in loaded.encoder.modules())
    given = AddCropFeatures(encoder)
    assert given.encoder is encoder  # a module passed in is used as given
    crops = torch.rand(4, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(loaded.encoder(crops), encoder(crops), atol=1e-5, rtol=1e-4)
