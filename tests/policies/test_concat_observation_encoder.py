"""Tests for :class:`sir_pyg.policies.concat_observation_encoder.ConcatObservationEncoder`."""

from __future__ import annotations

import pytest
import torch

from sir_pyg import constants as c
from sir_pyg.policies.base import ObservationEncoder, ObservationEncoding
from sir_pyg.policies.concat_observation_encoder import ConcatObservationEncoder
from sir_pyg.policies.image_observation_encoder import ImageObservationEncoder
from sir_pyg.policies.point_cloud_observation_encoder import PointCloudObservationEncoder


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class Constant(ObservationEncoder):
    """Tokens filled with one value, a logged loss and an aux loss."""

    def __init__(self, value: float, tokens: int, width: int = 4) -> None:
        super().__init__()
        self.value, self.out_channels, self.num_tokens = value, width, tokens

    def forward(self, obs, goal, losses=True):
        b = goal.size(0)
        t = torch.full((b, self.num_tokens, self.out_channels), self.value)
        return ObservationEncoding(t, torch.tensor(self.value), {"l": torch.tensor(1.0)})


def test_tokens_are_concatenated_in_order_and_losses_summed():
    enc = ConcatObservationEncoder([Constant(1.0, 2), Constant(3.0, 1)])
    assert (enc.out_channels, enc.num_tokens) == (4, 3)
    out = enc({}, torch.zeros(5, 7))
    assert out.tokens.shape == (5, 3, 4)
    assert out.tokens[:, :2].eq(1).all() and out.tokens[:, 2].eq(3).all()
    assert out.aux_loss.item() == 4.0
    assert set(out.losses) == {"0/l", "1/l"}


def test_image_and_point_cloud_encoders_compose():
    torch.manual_seed(0)
    image = ImageObservationEncoder(out_channels=8, num_views=2)
    points = PointCloudObservationEncoder(8, num_patches=4, patch_size=8, hidden_channels=8)
    enc = ConcatObservationEncoder([image, points]).eval()
    batch = {
        c.IMAGE: torch.randint(0, 256, (2, 2, 3, 16, 16), dtype=torch.uint8),
        c.POINTS: torch.rand(2, 50, 6),
    }
    goal = torch.zeros(2, 3)
    with torch.no_grad():
        out = enc(batch, goal)
        assert out.tokens.shape == (2, 6, 8)
        assert torch.equal(out.tokens[:, :2], image(batch, goal).tokens)
        assert torch.equal(out.tokens[:, 2:], points(batch, goal).tokens)
    assert repr(enc).startswith("ConcatObservationEncoder([ImageObservationEncoder(")


def test_bad_input():
    with pytest.raises(ValueError, match="at least one encoder"):
        ConcatObservationEncoder([])
    with pytest.raises(ValueError, match="token widths differ"):
        ConcatObservationEncoder([Constant(1.0, 1, 4), Constant(1.0, 1, 8)])
    with pytest.raises(TypeError, match=r"`encoders\[1\]` must be an ObservationEncoder"):
        ConcatObservationEncoder([Constant(1.0, 1), torch.nn.Linear(2, 2)])
