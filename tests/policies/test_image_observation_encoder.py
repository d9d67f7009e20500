"""Tests for :class:`sir_pyg.policies.image_observation_encoder.ImageObservationEncoder`."""

from __future__ import annotations

import pytest
import torch
from torch_geometric.data import Batch, Data
from torchvision.models import ResNet18_Weights

from sir_pyg import constants as c
from sir_pyg.policies.base import ObservationEncoder, ObservationEncoding
from sir_pyg.policies.image_observation_encoder import ImageObservationEncoder

B, V, H, W, G = 2, 3, 16, 16, 6


@pytest.fixture(autouse=True)
def one_thread():
    # Small convolutions run faster on one thread than on two contended ones.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def images(seed: int = 0, b: int = B, v: int = V) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, v, 3, H, W), generator=g, dtype=torch.uint8)


def goals(seed: int = 0) -> torch.Tensor:
    return torch.randn(B, G, generator=torch.Generator().manual_seed(100 + seed))


def make(**kw) -> ImageObservationEncoder:
    torch.manual_seed(0)
    return ImageObservationEncoder(**{"out_channels": 16, "num_views": V, **kw})


def randomise_film(enc: ImageObservationEncoder) -> None:
    # FiLM starts at the identity (zero weights); give it weights so the goal matters.
    assert enc.films is not None
    torch.manual_seed(1)
    for lin in enc.films:
        torch.nn.init.normal_(lin.weight, std=0.3)


def test_shapes_interface_and_batch_forms():
    enc = make().eval()
    assert isinstance(enc, ObservationEncoder)
    assert (enc.out_channels, enc.num_tokens) == (16, V)
    img = images()
    batch = Batch.from_data_list([Data(image=img[i : i + 1]) for i in range(B)])
    out = enc(batch, goals())
    assert isinstance(out, ObservationEncoding)
    assert out.tokens.shape == (B, V, 16)
    assert out.aux_loss.dim() == 0 and out.aux_loss.item() == 0.0
    assert out.node_masks == {} and out.graphs == {}
    with torch.no_grad():
        assert torch.allclose(enc({c.IMAGE: img}, goals()).tokens, out.tokens)
    assert not torch.equal(out.tokens[:, 0], out.tokens[:, 1])  # views differ


def test_uint8_images_are_imagenet_normalised():
    enc = make().eval()
    white = torch.full((1, V, 3, 4, 4), 255, dtype=torch.uint8)
    x = enc.normalize(white.flatten(0, 1))
    want = (1.0 - torch.tensor([0.485, 0.456, 0.406])) / torch.tensor([0.229, 0.224, 0.225])
    assert torch.allclose(x[0, :, 0, 0], want)


def test_resize_feeds_the_backbone_the_resampled_image():
    img = torch.randint(0, 256, (B, V, 3, 32, 32), dtype=torch.uint8)
    small = make(resize=16).eval()
    seen: list[tuple[int, ...]] = []
    small.stem.register_forward_hook(lambda m, i, o: seen.append(tuple(i[0].shape)))
    with torch.no_grad():
        tokens = small({c.IMAGE: img}, goals()).tokens
        # the same network on the images resampled by hand gives the same tokens
        x = small.normalize(img.flatten(0, 1))
        x = torch.nn.functional.interpolate(x, size=(16, 16), mode="bilinear", antialias=True)
        want = small.proj(small.backbone(x)).view(B, V, 16)
        # images already at the size pass unchanged
        same = small({c.IMAGE: img[..., :16, :16]}, goals()).tokens
        plain = make().eval()({c.IMAGE: img[..., :16, :16]}, goals()).tokens
    assert seen[0] == (B * V, 3, 16, 16)
    torch.testing.assert_close(tokens, want)
    torch.testing.assert_close(same, plain)  # same seed, same weights
    assert "resize=16" in repr(small) and "resize" not in repr(make())
    for bad in (8, 0, True, 32.0):
        with pytest.raises(ValueError, match=r"`resize` must be an int >= 16 or None"):
            make(resize=bad)


def test_permuting_views_permutes_tokens():
    enc = make().eval()
    img = images()
    perm = torch.tensor([2, 0, 1])
    with torch.no_grad():
        a = enc({c.IMAGE: img}, goals()).tokens
        b = enc({c.IMAGE: img[:, perm]}, goals()).tokens
    assert torch.allclose(b, a[:, perm], atol=1e-5)


def test_film_depends_on_goal_and_plain_does_not():
    img = {c.IMAGE: images()}
    plain = make().eval()
    with torch.no_grad():
        assert torch.equal(plain(img, goals(0)).tokens, plain(img, goals(1)).tokens)
        # a goal of any width is ignored without FiLM
        assert torch.equal(plain(img, torch.zeros(B, 3)).tokens, plain(img, goals(0)).tokens)

    film = make(film=True, goal_channels=G).eval()
    with torch.no_grad():
        # zero-initialised FiLM is the identity: equal to the same ResNet without FiLM
        same = make().eval()
        assert torch.allclose(film(img, goals(0)).tokens, same(img, goals(0)).tokens)
        randomise_film(film)
        a, b = film(img, goals(0)).tokens, film(img, goals(1)).tokens
    assert not torch.allclose(a, b, atol=1e-4)
    # each sample is conditioned on its own goal: changing sample 1's goal leaves sample 0
    g2 = goals(0).clone()
    g2[1] = goals(1)[1]
    with torch.no_grad():
        c2 = film(img, g2).tokens
    assert torch.allclose(c2[0], a[0], atol=1e-5) and not torch.allclose(c2[1], a[1], atol=1e-4)


def test_gradient_reaches_the_resnet_and_film():
    enc = make(film=True, goal_channels=G).train()
    enc({c.IMAGE: images()}, goals()).tokens.square().sum().backward()
    assert all(p.requires_grad for p in enc.parameters())  # fine-tuned, nothing frozen
    for name in ("stem.0.weight", "stages.0.0.conv1.weight", "stages.3.1.conv2.weight"):
        grad = dict(enc.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    assert enc.films is not None and enc.films[0].weight.grad.abs().sum() > 0


def test_weights_argument():
    assert ImageObservationEncoder(weights=None).weights is None
    assert repr(make(film=True, goal_channels=G)) == (
        "ImageObservationEncoder(out_channels=16, num_views=3, film=True, goal_channels=6, "
        "weights=None)"
    )
    # names resolve to torchvision enums (nothing is downloaded until the model is built)
    from sir_pyg.policies.image_observation_encoder import _resolve_weights

    assert _resolve_weights("IMAGENET1K_V1") is ResNet18_Weights.IMAGENET1K_V1
    assert _resolve_weights("ResNet18_Weights.DEFAULT") is ResNet18_Weights.DEFAULT
    with pytest.raises(ValueError, match="`weights` must be a ResNet18_Weights name"):
        ImageObservationEncoder(weights="imagenet")


def test_bad_input():
    enc = make()
    with pytest.raises(KeyError, match="needs the batch field `image`; the batch has"):
        enc(Batch.from_data_list([Data(points=torch.zeros(1, 4, 6))]), goals())
    with pytest.raises(ValueError, match=r"`image` must have shape \[\*, 3, 3, \*, \*\]"):
        enc({c.IMAGE: images(v=2)}, goals())
    with pytest.raises(ValueError, match=r"must be uint8, got torch\.float32"):
        enc({c.IMAGE: images().float()}, goals())
    film = make(film=True, goal_channels=G)
    with pytest.raises(ValueError, match=r"`goal` must have shape \[2, 6\]"):
        film({c.IMAGE: images()}, torch.zeros(B, G + 1))
    with pytest.raises(ValueError, match="`film=True` needs `goal_channels`"):
        ImageObservationEncoder(film=True)
    with pytest.raises(ValueError, match="`num_views` must be a positive int"):
        ImageObservationEncoder(num_views=0)


# --- backbone="crop_encoder": the project's own pre-trained ResNet8, fine-tuned -------------


def resnet18_keys() -> list[str]:
    """The ResNet18 layout's state dict keys as the encoder had them before the crop
    encoder was added (what existing policy checkpoints hold)."""
    from torchvision.models import resnet18

    net = resnet18()
    old = torch.nn.Module()
    old.stem = torch.nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
    old.stages = torch.nn.ModuleList([net.layer1, net.layer2, net.layer3, net.layer4])
    old.pool = torch.nn.AdaptiveAvgPool2d(1)
    old.proj = torch.nn.Linear(512, 16)
    return list(old.state_dict())


@pytest.fixture
def crop_checkpoint(tmp_path) -> str:
    """A small ResNet8 saved by ``save_encoder``, with non-trivial BatchNorm statistics
    (so that eval-mode equality says the running stats were loaded too)."""
    from sir_pyg.encoders import ResNet8, save_encoder

    torch.manual_seed(3)
    net = ResNet8(embedding_dim=5, widths=(4, 8, 8))
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            torch.nn.init.uniform_(module.weight, 0.5, 1.5)
    return str(save_encoder(net, tmp_path / "crop_resnet8.pt"))


def make_crop(path: str, **kw) -> ImageObservationEncoder:
    return make(backbone="crop_encoder", pretrained=path, **kw)


def test_resnet18_default_keeps_its_state_dict_keys():
    assert list(make().state_dict()) == resnet18_keys()
    film = list(make(film=True, goal_channels=G).state_dict())
    assert film == resnet18_keys() + [
        f"films.{i}.{p}" for i in range(4) for p in ("weight", "bias")
    ]
    assert make().pretrained is None and make().backbone_name == "resnet18"


def test_crop_encoder_starts_from_the_checkpoint(crop_checkpoint: str):
    from sir_pyg.encoders import read_checkpoint

    saved = read_checkpoint(crop_checkpoint)["state_dict"]
    enc = make_crop(crop_checkpoint)
    state = enc.state_dict()
    # The ResNet8's fc is the embedding map `embed`; everything else keeps its name.
    renamed = {("embed." + k[3:] if k.startswith("fc.") else k): v for k, v in saved.items()}
    assert set(state) == set(renamed) | {"proj.weight", "proj.bias"}
    for key, value in renamed.items():
        assert torch.equal(state[key], value), key
    assert torch.equal(enc.stem[0].weight, saved["stem.0.weight"])  # the first stage
    assert enc.proj.in_features == 5 and len(enc.stages) == 3
    assert repr(enc) == (
        f"ImageObservationEncoder(out_channels=16, num_views=3, film=False, "
        f"backbone='crop_encoder', pretrained={crop_checkpoint!r})"
    )


def test_crop_encoder_is_fine_tuned(crop_checkpoint: str):
    enc = make_crop(crop_checkpoint)
    # load_encoder returns it frozen and in eval mode: both are undone.
    assert all(m.training for m in enc.modules())
    assert all(p.requires_grad for p in enc.parameters())
    enc({c.IMAGE: images()}, goals()).tokens.square().sum().backward()
    for name in ("stem.0.weight", "stages.0.conv1.weight", "stages.2.conv2.weight", "embed.weight"):
        grad = dict(enc.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    # A training step changes the first stage away from the checkpoint's weights.
    before = enc.stem[0].weight.detach().clone()
    torch.optim.SGD(enc.parameters(), lr=0.1).step()
    assert not torch.equal(enc.stem[0].weight, before)


def test_crop_encoder_features_are_the_resnet8_on_the_frame_in_0_1(crop_checkpoint: str):
    from sir_pyg.encoders import ResNet8, load_encoder

    enc = make_crop(crop_checkpoint).eval()
    img = images()
    frames = img.flatten(0, 1)
    reference = load_encoder(crop_checkpoint, ResNet8)
    with torch.no_grad():
        x = enc.normalize(frames)
        assert torch.equal(x, frames.float() / 255.0)  # no ImageNet standardisation
        want = reference(frames.float() / 255.0)
        assert torch.equal(enc.backbone(x), want)
        tokens = enc({c.IMAGE: img}, goals()).tokens
    assert tokens.shape == (B, V, 16)
    torch.testing.assert_close(tokens, enc.proj(want).view(B, V, 16), rtol=0, atol=0)


def test_crop_encoder_permuting_views_permutes_tokens(crop_checkpoint: str):
    enc = make_crop(crop_checkpoint).eval()
    img, perm = images(), torch.tensor([2, 0, 1])
    with torch.no_grad():
        a = enc({c.IMAGE: img}, goals()).tokens
        b = enc({c.IMAGE: img[:, perm]}, goals()).tokens
    assert torch.allclose(b, a[:, perm], atol=1e-6)
    assert not torch.equal(a[:, 0], a[:, 1])


def test_crop_encoder_with_film(crop_checkpoint: str):
    img = {c.IMAGE: images()}
    film = make_crop(crop_checkpoint, film=True, goal_channels=G).eval()
    assert film.films is not None and [lin.out_features for lin in film.films] == [8, 16, 16]
    with torch.no_grad():
        # zero-initialised FiLM starts from the pre-trained network
        plain = make_crop(crop_checkpoint).eval()
        plain.proj.load_state_dict(film.proj.state_dict())
        assert torch.allclose(film(img, goals(0)).tokens, plain(img, goals(0)).tokens)
        randomise_film(film)
        assert not torch.allclose(film(img, goals(0)).tokens, film(img, goals(1)).tokens)


def test_crop_encoder_refuses_bad_combinations_and_checkpoints(crop_checkpoint: str, tmp_path):
    from sir_pyg.encoders import PointNetEncoder, ResNet8, save_encoder

    with pytest.raises(ValueError, match=r"`backbone` must be one of \('resnet18', 'crop_enc"):
        make(backbone="vgg")
    with pytest.raises(ValueError, match=r"backbone='crop_encoder' needs `pretrained`.*None"):
        make(backbone="crop_encoder")
    with pytest.raises(ValueError, match=r"`weights` \('IMAGENET1K_V1'\) are torchvision"):
        make_crop(crop_checkpoint, weights="IMAGENET1K_V1")
    with pytest.raises(ValueError, match=r"`pretrained` \('.*crop_resnet8\.pt'\) is a crop-enc"):
        make(pretrained=crop_checkpoint)
    missing = tmp_path / "none.pt"
    with pytest.raises(FileNotFoundError, match=r"encoder checkpoint '.*none\.pt' does not exist"):
        make_crop(str(missing))
    points = save_encoder(PointNetEncoder(embedding_dim=4), tmp_path / "points.pt")
    with pytest.raises(
        ValueError, match=r"'.*points\.pt' holds a PointNetEncoder, expected ResNet8"
    ):
        make_crop(str(points))
    rgbd = save_encoder(ResNet8(in_channels=4, widths=(4, 4, 4)), tmp_path / "rgbd.pt")
    with pytest.raises(ValueError, match=r"'.*rgbd\.pt' holds a ResNet8 of 4 input channels"):
        make_crop(str(rgbd))
