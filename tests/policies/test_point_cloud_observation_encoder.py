"""Tests for :mod:`sir_pyg.policies.point_cloud_observation_encoder`."""

from __future__ import annotations

import pytest
import torch
from torch_geometric.data import Batch, Data

from sir_pyg import constants as c
from sir_pyg.policies.base import ObservationEncoder
from sir_pyg.policies.point_cloud_observation_encoder import (
    PointCloudObservationEncoder,
    farthest_point_sampling,
    knn_group,
)

B, P = 2, 160


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def cloud(seed: int = 0, b: int = B, p: int = P) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(b, p, 3, generator=g) * torch.tensor([0.8, 0.6, 0.3])
    rgb = torch.rand(b, p, 3, generator=g)
    return torch.cat([xyz, rgb], dim=-1)


def make(**kw) -> PointCloudObservationEncoder:
    torch.manual_seed(0)
    args = {"out_channels": 16, "num_patches": 8, "patch_size": 12, "hidden_channels": 16}
    return PointCloudObservationEncoder(**{**args, **kw})


def brute_fps(pos: torch.Tensor, num: int) -> list[int]:
    centre = (pos.min(0).values + pos.max(0).values) / 2
    picked = [int(((pos - centre) ** 2).sum(-1).argmax())]
    while len(picked) < num:
        d = torch.stack([((pos - pos[i]) ** 2).sum(-1) for i in picked]).min(0).values
        picked.append(int(d.argmax()))
    return picked


def test_farthest_point_sampling_known_answer():
    pos = torch.tensor(
        [[0, 0, 0], [1, 2, 0], [5, 1, 1], [4, 3, 0.5], [0.5, 0.2, 0]], dtype=torch.float64
    )
    # bounding-box centre (2.5, 1.5, 0.5): point 0 is farthest (8.75); then the point
    # farthest from it is 2 (27), then 3 (min distance 5.25 beats 5 and 0.29)
    assert farthest_point_sampling(pos[None], 3).tolist() == [[0, 2, 3]]
    pts = cloud()[..., :3]
    got = farthest_point_sampling(pts, 10)
    assert [got[i].tolist() for i in range(B)] == [brute_fps(pts[i], 10) for i in range(B)]


def test_knn_group_matches_sorting():
    pts = cloud()[..., :3]
    centres = pts[:, :4]
    got = knn_group(pts, centres, 5)
    for b in range(B):
        for m in range(4):
            want = ((pts[b] - centres[b, m]) ** 2).sum(-1).argsort()[:5]
            assert got[b, m].tolist() == want.tolist()
    assert bool((got[:, :, 0] == torch.arange(4)).all())  # a centre is its own nearest


def test_shapes_and_batch_forms():
    enc = make()
    assert isinstance(enc, ObservationEncoder)
    assert (enc.out_channels, enc.num_tokens) == (16, 8)
    pts = cloud()
    batch = Batch.from_data_list([Data(points=pts[i : i + 1]) for i in range(B)])
    out = enc(batch, torch.zeros(B, 5))
    assert out.tokens.shape == (B, 8, 16)
    assert out.aux_loss.item() == 0.0
    assert torch.allclose(enc({c.POINTS: pts}, torch.ones(B, 3)).tokens, out.tokens)
    assert "num_patches=8" in repr(enc)


def test_tokens_do_not_depend_on_point_order():
    enc = make()
    pts = cloud(1)
    perm = torch.stack(
        [torch.randperm(P, generator=torch.Generator().manual_seed(s)) for s in (2, 3)]
    )
    shuffled = pts.gather(1, perm.unsqueeze(-1).expand(-1, -1, 6))
    a = enc({c.POINTS: pts}, torch.zeros(B, 1)).tokens
    b = enc({c.POINTS: shuffled}, torch.zeros(B, 1)).tokens
    assert torch.allclose(a, b, atol=1e-6)
    # also with duplicates (clouds padded by repetition, as the transform pads them)
    padded = torch.cat([pts[:, :100], pts[:, :60]], dim=1)
    a = enc({c.POINTS: padded}, torch.zeros(B, 1)).tokens
    b = enc({c.POINTS: padded.flip(1)}, torch.zeros(B, 1)).tokens
    assert torch.allclose(a, b, atol=1e-6)


def test_translation_changes_only_the_positional_part():
    enc = make()
    pts = cloud(4)
    shift = torch.tensor([0.3, -0.2, 0.1, 0.0, 0.0, 0.0])
    patch, pos, centres = enc.patches(pts)
    patch2, pos2, centres2 = enc.patches(pts + shift)
    assert torch.allclose(centres2, centres + shift[:3], atol=1e-6)
    assert torch.allclose(patch2, patch, atol=1e-5)
    assert not torch.allclose(pos2, pos, atol=1e-3)
    tokens = enc({c.POINTS: pts}, torch.zeros(B, 1)).tokens
    assert torch.allclose(tokens, patch + pos)
    # colours feed the patch part
    recoloured = pts.clone()
    recoloured[..., 3:] = 1 - recoloured[..., 3:]
    assert not torch.allclose(enc.patches(recoloured)[0], patch, atol=1e-3)


def test_gradients_reach_every_part():
    enc = make()
    enc({c.POINTS: cloud()}, torch.zeros(B, 1)).tokens.square().sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_bad_input():
    enc = make()
    with pytest.raises(KeyError, match="needs the batch field `points`"):
        enc({c.IMAGE: torch.zeros(1)}, torch.zeros(B, 1))
    with pytest.raises(ValueError, match=r"`points` must have shape \[\*, \*, 6\]"):
        enc({c.POINTS: cloud()[..., :3]}, torch.zeros(B, 1))
    with pytest.raises(ValueError, match="has 10 points per cloud"):
        enc({c.POINTS: cloud(p=10)}, torch.zeros(B, 1))
    bad = cloud()
    bad[0, 5, 1] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        enc({c.POINTS: bad}, torch.zeros(B, 1))
    with pytest.raises(ValueError, match="must be float"):
        enc({c.POINTS: cloud().long()}, torch.zeros(B, 1))
    with pytest.raises(ValueError, match="`in_channels` must be an int >= 3"):
        PointCloudObservationEncoder(in_channels=2)
