"""Inference copies of the crop encoders: same outputs, no BatchNorm left, input untouched."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from sir_pyg.data.transforms import AddCropFeatures
from sir_pyg.encoders import PointNetEncoder, ResNet8, ResNet18Encoder, save_encoder
from sir_pyg.encoders.inference import (
    fold_batch_norms,
    for_inference,
    native_bfloat16,
    resolve_precision,
)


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


def test_resolve_precision() -> None:
    assert resolve_precision("float32") is torch.float32
    assert resolve_precision("bfloat16") is torch.bfloat16
    want = torch.bfloat16 if native_bfloat16() else torch.float32
    assert resolve_precision("auto") is want
    caps = torch.cpu.get_capabilities()
    assert native_bfloat16() == bool(caps.get("amx_bf16") or caps.get("avx512_bf16"))
    with pytest.raises(ValueError, match="'fp16'"):
        resolve_precision("fp16")
    with pytest.raises(ValueError, match="floating-point"):
        for_inference(ResNet8(), torch.int8)


def test_bfloat16_copies_stay_close_to_float32() -> None:
    torch.manual_seed(0)
    for encoder, x in (
        (_trained_statistics(ResNet8()), torch.rand(8, 3, 64, 64)),
        (PointNetEncoder(embedding_dim=16).eval(), torch.randn(8, 64, 3) * 0.05),
    ):
        fast = for_inference(encoder, torch.bfloat16)
        assert all(p.dtype == torch.bfloat16 for p in fast.parameters())
        with torch.no_grad():
            want = encoder(x)
            got = fast(x.to(torch.bfloat16)).float()
        rel = float((got - want).norm() / want.norm())
        assert 0 < rel < 0.02, rel  # rounded (not silently float32), but close


def test_crop_transform_precision(tmp_path: Path) -> None:
    encoder = _trained_statistics(ResNet8(embedding_dim=6, widths=(8, 8, 8)))
    path = str(save_encoder(encoder, tmp_path / "crop.pt"))
    views = {"cam": _crop_view()}
    exact = AddCropFeatures(path)(views)["cam"].x_crop
    half = AddCropFeatures(path, precision="bfloat16")
    assert next(half.encoder.parameters()).dtype == torch.bfloat16
    got = half(views)["cam"].x_crop
    assert got.dtype == torch.float32 and got.shape == exact.shape
    assert float((got - exact).norm() / exact.norm()) < 0.02
    assert not torch.equal(got, exact)
    with pytest.raises(ValueError, match="precision"):
        AddCropFeatures(path, precision="half")
    with pytest.raises(ValueError, match="precision"):
        AddCropFeatures(encoder, precision="half")  # checked for modules too


def _crop_view():  # type: ignore[no-untyped-def]
    from torch_geometric.data import Data

    gen = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (32, 32, 3), dtype=torch.uint8, generator=gen)
    mask = torch.zeros(2, 32, 32, dtype=torch.bool)
    mask[0, 4:12, 3:20] = True
    mask[1, 20:30, 18:28] = True
    return Data(rgb=rgb, mask=mask, num_nodes=2)


def _failing_backend(gm, example_inputs):  # type: ignore[no-untyped-def]
    raise RuntimeError("no compiler on this machine")


def test_compiled_crop_encoder_falls_back_to_eager_with_a_warning(tmp_path: Path) -> None:
    encoder = _trained_statistics(ResNet8(embedding_dim=6, widths=(8, 8, 8)))
    path = str(save_encoder(encoder, tmp_path / "crop.pt"))
    views = {"cam": _crop_view()}
    want = AddCropFeatures(path)(views)["cam"].x_crop
    t = AddCropFeatures(path)
    assert t.compile_encoder(backend=_failing_backend)
    with pytest.warns(RuntimeWarning, match="compiled encoder failed.*encoding eagerly"):
        got = t(views)["cam"].x_crop
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(t(views)["cam"].x_crop, want)  # no second warning needed
    from sir_pyg.data.transforms import AddPointFeatures

    assert not AddPointFeatures(None).compile_encoder()  # positions only: nothing to compile


@pytest.mark.slow
def test_compiled_crop_encoder_equals_eager(tmp_path: Path) -> None:
    encoder = _trained_statistics(ResNet8(embedding_dim=6, widths=(8, 8, 8)))
    path = str(save_encoder(encoder, tmp_path / "crop.pt"))
    eager, compiled = AddCropFeatures(path), AddCropFeatures(path)
    assert compiled.compile_encoder()
    for n in (3, 9):  # padded to 8 and 16 rows, the padding cut off again
        crops = torch.rand(n, 3, 64, 64)
        torch.testing.assert_close(
            compiled._encode(crops), eager._encode(crops), atol=1e-4, rtol=1e-4
        )
    # no fallback taken: still the first settings, Inductor's C++ wrapper on this CPU
    settings = compiled.__dict__["_compiled"].settings
    assert settings["options"] == {"freezing": True, "cpp_wrapper": True}
