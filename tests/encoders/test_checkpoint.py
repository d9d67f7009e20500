"""Saving and loading frozen encoders: :func:`sir_pyg.encoders.save_encoder`,
:func:`sir_pyg.encoders.load_encoder` and :func:`sir_pyg.encoders.read_checkpoint`."""

from __future__ import annotations

import pickle
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import Tensor, nn

import sir_pyg
from sir_pyg.encoders import (
    ENCODER_REGISTRY,
    CropAutoencoder,
    CropDecoder,
    PointAutoencoder,
    PointNetDecoder,
    PointNetEncoder,
    ResNet8,
    ResNet18Encoder,
    load_encoder,
    read_checkpoint,
    register_encoder,
    save_encoder,
)

CROPS = torch.rand(3, 3, 64, 64, generator=torch.Generator().manual_seed(0))
POINTS = torch.randn(3, 40, 3, generator=torch.Generator().manual_seed(1))
EMBED = torch.randn(3, 16, generator=torch.Generator().manual_seed(2))

CASES: dict[str, tuple[Callable[[], nn.Module], Tensor]] = {
    "ResNet8": (lambda: ResNet8(embedding_dim=16, widths=(8, 16, 32)), CROPS),
    "ResNet18Encoder": (lambda: ResNet18Encoder(embedding_dim=16, normalize=True), CROPS),
    "PointNetEncoder": (lambda: PointNetEncoder(embedding_dim=16, hidden=(8, 16)), POINTS),
    "CropDecoder": (lambda: CropDecoder(16, widths=(16, 8, 4)), EMBED),
    "PointNetDecoder": (lambda: PointNetDecoder(16, num_points=20, hidden=(8,)), EMBED),
    "CropAutoencoder": (
        lambda: CropAutoencoder(
            ResNet8(embedding_dim=16, widths=(4, 8)), CropDecoder(16, widths=(8, 4))
        ),
        CROPS,
    ),
    "PointAutoencoder": (
        lambda: PointAutoencoder(PointNetEncoder(embedding_dim=16), PointNetDecoder(16)),
        POINTS,
    ),
}


def esc(path: Path) -> str:
    return re.escape(str(path))


def trained_like(module: nn.Module) -> nn.Module:
    """Perturb all parameters and BatchNorm statistics so a fresh module differs."""
    torch.manual_seed(123)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.05 * torch.randn_like(p))
        for name, buf in module.named_buffers():
            if name.endswith("running_mean"):
                buf.normal_(0, 0.1)
            elif name.endswith("running_var"):
                buf.uniform_(0.5, 1.5)
    return module.eval()


def test_every_encoder_class_is_covered() -> None:
    assert set(CASES) <= set(ENCODER_REGISTRY)
    assert {"ResNet8", "ResNet18Encoder", "PointNetEncoder"} <= set(CASES)


@pytest.mark.parametrize("name", list(CASES))
def test_round_trip_identical_outputs_and_frozen(name: str, tmp_path: Path) -> None:
    make, x = CASES[name]
    torch.manual_seed(0)
    module = trained_like(make())
    path = save_encoder(module, tmp_path / "sub" / "enc.pt", meta={"epochs": 3, "data": ["a"]})
    assert path == tmp_path / "sub" / "enc.pt" and path.is_file()
    assert [p.name for p in path.parent.iterdir()] == ["enc.pt"]  # no temp file left

    torch.manual_seed(99)  # a different init: the weights must come from the file
    loaded = load_encoder(path, expected_class=name)
    assert type(loaded) is type(module)
    assert not loaded.training and not any(m.training for m in loaded.modules())
    assert all(not p.requires_grad for p in loaded.parameters())
    with torch.no_grad():
        want, got = module(x), loaded(x)
    for w, g in zip(
        want if isinstance(want, tuple) else (want,), got if isinstance(got, tuple) else (got,)
    ):
        assert torch.equal(w, g)
    assert repr(loaded) == repr(module)

    meta = read_checkpoint(path)["meta"]
    assert meta["class"] == name
    assert meta["config"] == module.config()  # type: ignore[operator]
    assert meta["sir_pyg_version"] == sir_pyg.__version__
    assert meta["epochs"] == 3 and meta["data"] == ["a"]


def test_expected_class_accepts_a_type(tmp_path: Path) -> None:
    path = save_encoder(ResNet8(widths=(4,)), tmp_path / "r8.pt")
    assert isinstance(load_encoder(path, expected_class=ResNet8), ResNet8)
    assert isinstance(load_encoder(str(path)), ResNet8)


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError, match=f"{esc(path)}.*does not exist"):
        load_encoder(path)


def test_directory(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=f"{esc(tmp_path)}.*is a directory"):
        load_encoder(tmp_path)


def test_garbage_file(tmp_path: Path) -> None:
    path = tmp_path / "garbage.pt"
    path.write_bytes(b"this is not a checkpoint\x00\x01\x02" * 10)
    with pytest.raises(ValueError, match=f"{esc(path)}.*not a loadable torch file"):
        load_encoder(path)


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.pt"
    path.write_bytes(b"")
    with pytest.raises(ValueError, match=f"{esc(path)}.*not a loadable torch file"):
        load_encoder(path)


def test_truncated_file(tmp_path: Path) -> None:
    path = save_encoder(ResNet8(widths=(4, 8)), tmp_path / "full.pt")
    data = path.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=f"{esc(cut)}.*not a loadable torch file"):
        load_encoder(cut)


class _Evil:
    def __reduce__(self) -> tuple[object, ...]:
        return (print, ("pickled code ran",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
def test_pickled_objects_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "pickled.pt"
    torch.save({"state_dict": {}, "meta": _Evil()}, path)
    with pytest.raises(ValueError, match=f"{esc(path)}.*not a loadable torch file"):
        load_encoder(path)
    plain = tmp_path / "plain.pkl"
    plain.write_bytes(pickle.dumps({"state_dict": {}}))
    with pytest.raises(ValueError, match=f"{esc(plain)}.*not a loadable torch file"):
        load_encoder(plain)


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ([1, 2, 3], "holds a list, not a dict"),
        ({"weights": {}}, "expected 'state_dict' and 'meta'"),
        ({"state_dict": {"w": 1}, "meta": {}}, "'state_dict' is not a dict of tensors"),
        ({"state_dict": {}, "meta": "ResNet8"}, "'meta' is not a dict"),
        ({"state_dict": {}, "meta": {"config": {}}}, "no 'class' name"),
        ({"state_dict": {}, "meta": {"class": "ResNet8"}}, "no 'config' dict"),
    ],
)
def test_not_an_encoder_checkpoint(content: object, problem: str, tmp_path: Path) -> None:
    path = tmp_path / "other.pt"
    torch.save(content, path)
    with pytest.raises(ValueError, match=f"{esc(path)}.*not an sir_pyg encoder checkpoint"):
        load_encoder(path)
    with pytest.raises(ValueError, match=re.escape(problem)):
        load_encoder(path)


def _rewrite(path: Path, edit: Callable[[dict[str, Any]], object]) -> Path:
    checkpoint = torch.load(path, weights_only=True)
    edit(checkpoint)
    torch.save(checkpoint, path)
    return path


def test_unknown_class(tmp_path: Path) -> None:
    path = save_encoder(ResNet8(widths=(4,)), tmp_path / "r8.pt")
    _rewrite(path, lambda c: c["meta"].update({"class": "ResNet9000"}))
    with pytest.raises(ValueError, match=f"{esc(path)}.*unknown encoder class 'ResNet9000'"):
        load_encoder(path)


def test_expected_class_mismatch(tmp_path: Path) -> None:
    path = save_encoder(ResNet8(widths=(4,)), tmp_path / "r8.pt")
    with pytest.raises(ValueError, match=f"{esc(path)}.*holds a ResNet8, expected PointNetEncoder"):
        load_encoder(path, expected_class=PointNetEncoder)
    with pytest.raises(ValueError, match=f"{esc(path)}.*expected ResNet18Encoder"):
        load_encoder(path, expected_class="ResNet18Encoder")


def test_state_dict_mismatch(tmp_path: Path) -> None:
    path = save_encoder(ResNet8(widths=(4, 8)), tmp_path / "r8.pt")
    # Config says wider than the weights are.
    _rewrite(path, lambda c: c["meta"]["config"].update({"widths": [4, 16]}))
    with pytest.raises(ValueError, match=f"(?s){esc(path)}.*state_dict does not fit ResNet8.*size"):
        load_encoder(path)
    # A missing key.
    path2 = save_encoder(ResNet8(widths=(4, 8)), tmp_path / "r8b.pt")
    _rewrite(path2, lambda c: c["state_dict"].pop("fc.weight"))
    with pytest.raises(ValueError, match=f"(?s){esc(path2)}.*state_dict does not fit.*fc.weight"):
        load_encoder(path2)


def test_config_that_does_not_build(tmp_path: Path) -> None:
    path = save_encoder(ResNet8(widths=(4,)), tmp_path / "r8.pt")
    _rewrite(path, lambda c: c["meta"]["config"].update({"depth": 3}))
    with pytest.raises(ValueError, match=f"{esc(path)}.*cannot build ResNet8"):
        load_encoder(path)
    path2 = save_encoder(ResNet8(widths=(4,)), tmp_path / "r8b.pt")
    _rewrite(path2, lambda c: c["meta"]["config"].update({"embedding_dim": -1}))
    with pytest.raises(ValueError, match=f"{esc(path2)}.*`embedding_dim` must be a positive"):
        load_encoder(path2)


def test_save_refuses_bad_input(tmp_path: Path) -> None:
    enc = ResNet8(widths=(4,))
    with pytest.raises(ValueError, match="reserved key"):
        save_encoder(enc, tmp_path / "a.pt", meta={"class": "X"})
    with pytest.raises(ValueError, match="weights_only=True"):
        save_encoder(enc, tmp_path / "a.pt", meta={"when": object()})
    with pytest.raises(ValueError, match="keys must be str"):
        save_encoder(enc, tmp_path / "a.pt", meta={"nested": {1: 2}})
    with pytest.raises(ValueError, match="not a registered encoder class"):
        save_encoder(nn.Linear(2, 2), tmp_path / "a.pt")
    assert not (tmp_path / "a.pt").exists()


def test_register_encoder_rules() -> None:
    with pytest.raises(ValueError, match="already registered"):

        @register_encoder
        class ResNet8(nn.Module):  # a different class under a taken name
            def config(self) -> dict[str, object]:
                return {}

    with pytest.raises(ValueError, match="needs a `config"):

        @register_encoder
        class NoConfig(nn.Module):
            pass

    assert ENCODER_REGISTRY["ResNet8"].__module__ == "sir_pyg.encoders.resnet8"
    assert "NoConfig" not in ENCODER_REGISTRY
