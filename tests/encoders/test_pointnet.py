"""The PointNet point-cloud encoder, its decoder and the Chamfer-loss autoencoder."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from sir_pyg.encoders import PointAutoencoder, PointNetDecoder, PointNetEncoder, center_points

ATOL = 1e-5


def make_encoder(seed: int = 0, **kwargs: object) -> PointNetEncoder:
    torch.manual_seed(seed)
    return PointNetEncoder(**kwargs).eval()  # type: ignore[arg-type]


def clouds(n: int, num_points: int = 256, seed: int = 0) -> Tensor:
    """Centred point clouds of box surfaces (even index) and spheres (odd), random sizes."""
    gen = torch.Generator().manual_seed(seed)
    out = torch.empty(n, num_points, 3)
    rows = torch.arange(num_points)
    for i in range(n):
        extent = torch.rand(3, generator=gen) * 0.6 + 0.2
        if i % 2:
            v = torch.randn(num_points, 3, generator=gen)
            out[i] = v / v.norm(dim=1, keepdim=True) * extent.mean()
        else:
            u = torch.rand(num_points, 3, generator=gen) * 2 - 1
            face = torch.randint(0, 3, (num_points,), generator=gen)
            side = torch.randint(0, 2, (num_points,), generator=gen) * 2 - 1
            u[rows, face] = side.float()
            out[i] = u * extent / 2
    return center_points(out)[0]


def test_shapes_and_dtype() -> None:
    enc = make_encoder()
    z = enc(torch.randn(4, 100, 3))
    assert z.shape == (4, 64)
    assert z.dtype == torch.float32
    enc6 = make_encoder(in_channels=6, embedding_dim=10, hidden=(8, 16))
    assert enc6(torch.randn(2, 5, 6)).shape == (2, 10)
    assert enc.double()(torch.randn(2, 7, 3, dtype=torch.float64)).dtype == torch.float64
    assert repr(enc6) == "PointNetEncoder(in_channels=6, embedding_dim=10, hidden=(8, 16))"
    assert enc6.config() == {"in_channels": 6, "embedding_dim": 10, "hidden": [8, 16]}


def test_permutation_invariant_over_points() -> None:
    enc = make_encoder()
    x = torch.randn(3, 50, 3)
    gen = torch.Generator().manual_seed(1)
    perm = torch.stack([torch.randperm(50, generator=gen) for _ in range(3)])
    shuffled = torch.gather(x, 1, perm[..., None].expand(-1, -1, 3))
    torch.testing.assert_close(enc(shuffled), enc(x), atol=ATOL, rtol=0)


def test_batch_independent_in_train_mode_too() -> None:
    enc = make_encoder().train()
    x = torch.randn(5, 30, 3)
    full = enc(x)
    for i in range(5):
        torch.testing.assert_close(enc(x[i : i + 1]), full[i : i + 1], atol=ATOL, rtol=0)


def test_mask_ignores_padding() -> None:
    enc = make_encoder()
    x = torch.randn(2, 20, 3)
    mask = torch.ones(2, 20, dtype=torch.bool)
    mask[1, 7:] = False
    padded = x.masked_fill(~mask[..., None], float("nan")).requires_grad_(True)
    z = enc(padded, mask)
    torch.testing.assert_close(z[1:], enc(x[1:, :7]), atol=ATOL, rtol=0)
    torch.testing.assert_close(z[:1], enc(x[:1]), atol=ATOL, rtol=0)
    z.sum().backward()
    assert padded.grad is not None
    assert bool(torch.isfinite(padded.grad).all())
    assert bool((padded.grad[1, 7:] == 0).all())


def test_invalid_inputs_raise() -> None:
    enc = make_encoder()
    with pytest.raises(ValueError, match="`points` must have shape"):
        enc(torch.randn(2, 10, 4))
    with pytest.raises(ValueError, match="floating-point"):
        enc(torch.zeros(2, 10, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="at least one point"):
        enc(torch.zeros(2, 0, 3))
    with pytest.raises(ValueError, match="non-finite"):
        enc(torch.full((1, 4, 3), float("inf")))
    with pytest.raises(ValueError, match="leaves point set 0 empty"):
        enc(torch.zeros(2, 4, 3), torch.tensor([[False] * 4, [True] * 4]))
    with pytest.raises(ValueError, match="`hidden` must be a non-empty"):
        PointNetEncoder(hidden=())
    with pytest.raises(ValueError, match="`embedding_dim` must be a positive int"):
        PointNetEncoder(embedding_dim=0)


def test_center_points() -> None:
    x = torch.randn(2, 6, 3) + 5.0
    centred, centroid = center_points(x)
    torch.testing.assert_close(centroid, x.mean(1))
    torch.testing.assert_close(centred.mean(1), torch.zeros(2, 3), atol=1e-6, rtol=0)
    mask = torch.tensor([[True] * 6, [True, True, False, False, False, False]])
    centred, centroid = center_points(x.masked_fill(~mask[..., None], float("nan")), mask)
    torch.testing.assert_close(centroid[1], x[1, :2].mean(0))
    assert bool((centred[1, 2:] == 0).all())
    torch.testing.assert_close(centred[1, :2].sum(0), torch.zeros(3), atol=1e-5, rtol=0)


def test_decoder_and_autoencoder_shapes() -> None:
    torch.manual_seed(0)
    dec = PointNetDecoder(16, num_points=32, hidden=(20,))
    assert dec(torch.randn(3, 16)).shape == (3, 32, 3)
    ae = PointAutoencoder(PointNetEncoder(embedding_dim=16, hidden=(8,)), dec)
    recon, z = ae(torch.randn(3, 50, 3))
    assert recon.shape == (3, 32, 3) and z.shape == (3, 16)
    loss = ae.loss(torch.randn(3, 50, 3), torch.ones(3, 50, dtype=torch.bool))
    assert loss.dim() == 0 and bool(torch.isfinite(loss))
    with pytest.raises(ValueError, match=r"encoder.embedding_dim \(64\) must equal"):
        PointAutoencoder(PointNetEncoder(), dec)
    with pytest.raises(ValueError, match="`embedding` must have shape"):
        dec(torch.randn(3, 17))


def test_reconstruction_loss_decreases() -> None:
    torch.manual_seed(0)
    points = clouds(32, num_points=128)
    ae = PointAutoencoder(
        PointNetEncoder(embedding_dim=64, hidden=(32, 64, 128)),
        PointNetDecoder(64, num_points=128, hidden=(128, 128)),
    )
    opt = torch.optim.Adam(ae.parameters(), lr=1e-3)
    losses = []
    for _ in range(60):
        loss = ae.loss(points)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    with torch.no_grad():
        final = float(ae.loss(points))
    assert final < 0.5 * losses[0], (losses[0], final)
