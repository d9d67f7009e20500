"""Reconstruction pre-training of the crop encoders: :class:`sir_pyg.encoders.CropDecoder`
and :class:`sir_pyg.encoders.CropAutoencoder`."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from sir_pyg.encoders import CropAutoencoder, CropDecoder, ResNet8


def shapes_on_black(n: int, size: int = 64, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Coloured squares (even index) and discs (odd) on a black background, with masks."""
    gen = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    images = torch.zeros(n, 3, size, size)
    masks = torch.zeros(n, size, size, dtype=torch.bool)
    for i in range(n):
        colour = torch.rand(3, generator=gen) * 0.7 + 0.3
        cx, cy = torch.randint(size // 4, 3 * size // 4, (2,), generator=gen).tolist()
        r = int(torch.randint(size // 8, size // 4, (1,), generator=gen))
        if i % 2:
            mask = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
        else:
            mask = ((xx - cx).abs() <= r) & ((yy - cy).abs() <= r)
        images[i] = colour[:, None, None] * mask
        masks[i] = mask
    return images, masks


def make_autoencoder(seed: int = 0, background_weight: float = 0.1) -> CropAutoencoder:
    torch.manual_seed(seed)
    return CropAutoencoder(
        ResNet8(embedding_dim=37, widths=(8, 16, 32)),  # narrow: keeps the test fast
        CropDecoder(37, widths=(32, 16, 8)),
        background_weight=background_weight,
    )


def test_decoder_shapes_and_range() -> None:
    torch.manual_seed(0)
    dec = CropDecoder(37)
    assert dec.start_size == 4
    out = dec(torch.randn(3, 37) * 10)
    assert out.shape == (3, 3, 64, 64) and out.dtype == torch.float32
    assert bool(((out >= 0) & (out <= 1)).all())
    assert CropDecoder(8, out_size=32, widths=(16, 8), out_channels=1)(torch.randn(2, 8)).shape == (
        2,
        1,
        32,
        32,
    )
    assert (
        repr(dec)
        == "CropDecoder(embedding_dim=37, out_size=64, widths=(128, 64, 32), out_channels=3)"
    )
    with pytest.raises(ValueError, match=r"`out_size` \(60\) must be a multiple of"):
        CropDecoder(37, out_size=60)
    with pytest.raises(ValueError, match="`embedding` must have shape"):
        dec(torch.randn(3, 36))


def test_autoencoder_forward_and_plain_loss() -> None:
    ae = make_autoencoder()
    x, _ = shapes_on_black(4)
    recon, z = ae(x)
    assert recon.shape == x.shape and z.shape == (4, 37)
    torch.testing.assert_close(ae.loss(x), ((ae(x)[0] - x) ** 2).mean())
    with pytest.raises(ValueError, match="`crops` must have shape"):
        ae(torch.rand(2, 3, 32, 32))
    with pytest.raises(ValueError, match=r"encoder.embedding_dim \(37\) must equal"):
        CropAutoencoder(ResNet8(), CropDecoder(16))
    with pytest.raises(ValueError, match="`background_weight` must be in"):
        CropAutoencoder(ResNet8(), CropDecoder(37), background_weight=2.0)


def test_masked_loss_weights_object_pixels() -> None:
    ae = make_autoencoder(background_weight=0.25).eval()
    x, mask = shapes_on_black(4)
    with torch.no_grad():
        err = (ae(x)[0] - x) ** 2
        w = mask[:, None].float() + 0.25 * (~mask[:, None]).float()
        want = (w * err).sum() / (w.sum() * 3)
        torch.testing.assert_close(ae.loss(x, mask), want)
        torch.testing.assert_close(ae.loss(x, mask[:, None]), want)  # [B, 1, H, W] works too
        # An all-object mask is the plain MSE.
        torch.testing.assert_close(ae.loss(x, torch.ones_like(mask)), ae.loss(x))
    # Background weight 0: only object pixels count.
    only = make_autoencoder(background_weight=0.0).eval()
    with torch.no_grad():
        err = (only(x)[0] - x) ** 2
        want = err.permute(0, 2, 3, 1)[mask].mean()
        torch.testing.assert_close(only.loss(x, mask), want)
    with pytest.raises(ValueError, match="`mask` must have shape"):
        ae.loss(x, mask[:, :32])
    with pytest.raises(ValueError, match=r"`mask` must be <= 1.0"):
        ae.loss(x, mask.float() * 2)


def test_reconstruction_loss_decreases() -> None:
    ae = make_autoencoder()
    x, mask = shapes_on_black(32)
    opt = torch.optim.Adam(ae.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        loss = ae.loss(x, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    with torch.no_grad():
        final = ae.loss(x, mask).item()  # train mode: same BatchNorm statistics as step 0
    assert final < 0.5 * losses[0], (losses[0], final)
