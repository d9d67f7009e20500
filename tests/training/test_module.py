"""PolicyModule: schedule, checkpoints (save -> load gives identical actions, other
configs refused), NaN losses stop with a clear message, untrained baseline, DDP."""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from sir_pyg.policies.settings import (
    SETTINGS_KEYS,
    DiffusionHeadSettings,
    GraphEncoderSettings,
    ImageEncoderSettings,
    PointCloudEncoderSettings,
)
from sir_pyg.safe_load import UntrustedFileError
from sir_pyg.training import AgentFactory, PolicyModule, load_agent, warmup_step_decay

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policies"))
import itertools

from _tiny_policy import tiny_data, tiny_module
from conftest import WritesAFile, tiny_observation


@pytest.fixture(scope="module")
def dm(tiny_demo_file: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    return tiny_data(tiny_demo_file, tmp_path_factory.mktemp("cache"))


def trainer(root: Path, epochs: int, **kw: object) -> L.Trainer:
    return L.Trainer(
        max_epochs=epochs,
        accelerator="cpu",
        devices=1,
        default_root_dir=str(root),
        enable_progress_bar=False,
        enable_model_summary=False,
        logger=False,
        callbacks=[ModelCheckpoint(dirpath=str(root / "ckpt"), save_last=True)],
        **kw,  # type: ignore[arg-type]
    )


def test_schedule_warmup_then_step_decay() -> None:
    total = 100
    f = [warmup_step_decay(s, total) for s in range(total)]
    assert f[0] == pytest.approx(0.1)
    assert f[4] == pytest.approx(0.1 + 0.9 * 4 / 5)
    assert f[5] == 1.0 and f[14] == 1.0
    assert f[15] == 0.5 and f[25] == 0.25
    assert all(a >= b for a, b in itertools.pairwise(f[5:]))
    with pytest.raises(ValueError, match="total_steps"):
        warmup_step_decay(0, 0)


def test_fit_then_checkpoint_gives_identical_actions(dm, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(0)
    module = tiny_module(dm)
    t = trainer(tmp_path, 2)
    t.fit(module, datamodule=dm)
    ckpt = tmp_path / "ckpt" / "last.ckpt"
    assert ckpt.is_file()
    # Pickling the data module (ddp_spawn does) leaves the finished fit's Trainer behind.
    assert dm.trainer is t
    shipped = pickle.loads(pickle.dumps(dm))
    assert shipped.trainer is None and shipped.views == dm.views
    assert next(iter(shipped.val_dataloader())) is not None
    obs = tiny_observation(7, 3)
    live = AgentFactory(dict(module.hparams), module.state_dict())()
    loaded = load_agent(str(ckpt))
    live.reset()
    loaded.reset()
    a, sub_a = live.plan(obs)
    b, sub_b = loaded.plan(obs)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (10, 7) and np.isfinite(a).all()
    assert sub_a == sub_b and set(sub_a) == set(dm.views)
    for view, sg in sub_a.items():
        assert len(sg.names) == len(sg.kept) == len(sg.score) == len(sg.weight) > 0
        assert sum(sg.kept) == len(obs.relevant & set(sg.names)), view
    # A deployment agent compiles its sampler (lazily, at the first plan: not run here).
    assert load_agent(str(ckpt), compile=True).compiled  # type: ignore[attr-defined]
    assert not loaded.compiled  # type: ignore[attr-defined]
    assert load_agent(str(ckpt), policy_threads=1).policy_threads == 1  # type: ignore[attr-defined]
    assert loaded.policy_threads is None  # type: ignore[attr-defined]
    # A checkpoint from elsewhere whose hyperparameters unpickle into code is refused.
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.ckpt"
    state = torch.load(ckpt, weights_only=True)
    state["hyper_parameters"]["graph"] = WritesAFile(marker)
    torch.save(state, evil)
    with pytest.raises(UntrustedFileError, match=r"checkpoint .*evil.ckpt.*trust_checkpoint"):
        load_agent(str(evil))
    assert not marker.exists()
    # The module also loads with Lightning's own loader, weights_only (plain hparams).
    again = PolicyModule.load_from_checkpoint(str(ckpt), weights_only=True)
    assert again.policy.normalizer.fitted
    # The untrained baseline shares the statistics but not the weights.
    base = module.untrained_agent_factory()()
    base.reset()
    c, _ = base.plan(obs)
    assert not np.allclose(a, c)


def test_checkpoint_of_another_config_is_refused(dm, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    module = tiny_module(dm)
    t = trainer(tmp_path, 1)
    t.fit(module, datamodule=dm)
    other = tiny_module(dm, graph={"variant": "topk", "k": 3, "hidden_channels": 32})
    with pytest.raises(ValueError, match=r"other settings.*graph"):
        trainer(tmp_path / "b", 2).fit(
            other, datamodule=dm, ckpt_path=str(tmp_path / "ckpt" / "last.ckpt")
        )


def test_nan_loss_stops_with_a_clear_message_and_keeps_the_checkpoint(
    dm,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,  # type: ignore[no-untyped-def]
) -> None:
    module = tiny_module(dm)
    trainer(tmp_path, 1).fit(module, datamodule=dm)
    good = tmp_path / "ckpt" / "last.ckpt"
    stamp = good.stat().st_mtime_ns
    monkeypatch.setattr(module.policy.head, "loss", lambda *a, **k: torch.tensor(float("nan")))
    with pytest.raises(
        FloatingPointError,
        match=r"non-finite (train|val) loss nan.*Last good checkpoint: .*last.ckpt",
    ):
        trainer(tmp_path, 3).fit(module, datamodule=dm, ckpt_path=str(good))
    assert good.stat().st_mtime_ns == stamp
    torch.load(good, weights_only=False)


def test_bad_settings() -> None:
    with pytest.raises(ValueError, match=r"model\.observation must be one of"):
        PolicyModule(observation="video", node_dim=4)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"model\.head must be one of"):
        PolicyModule(head="gpt", node_dim=4)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"model\.graph\.variant must be one of .*'best'"):
        PolicyModule(node_dim=4, graph={"variant": "best"})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"model\.graph\.hiden_channels: .*'hidden_channels'"):
        PolicyModule(node_dim=4, graph={"variant": "sir", "hiden_channels": 3})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"model\.diffusion\.heads must divide width \(32\)"):
        PolicyModule(node_dim=4, diffusion={"width": 32, "heads": 5})  # type: ignore[arg-type]
    # The plain-dict forms name the key as written.
    with pytest.raises(ValueError, match=r"model\.head_kwargs\.widht: .*did you mean 'width'"):
        PolicyModule(node_dim=4, head_kwargs={"widht": 3})
    with pytest.raises(ValueError, match=r"model\.encoder\.pionts: .*image, points"):
        PolicyModule(observation="image_pointcloud", encoder={"pionts": {}})
    with pytest.raises(ValueError, match=r"model\.head_kwargs: disagrees with model\.diffusion"):
        PolicyModule(node_dim=4, head_kwargs={"width": 64}, diffusion=DiffusionHeadSettings())
    with pytest.raises(TypeError, match=r"model\.graph must be a GraphEncoderSettings"):
        PolicyModule(node_dim=4, graph=[("variant", "sir")])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="node_dim must be >= 1"):
        PolicyModule()
    with pytest.raises(ValueError, match="no `scene_graph`"):
        AgentFactory({"scene_graph": None}, {})


def test_settings_in_hyperparameters_are_plain_and_complete() -> None:
    """Typed settings, plain dicts and the older one-dict forms build the same model; the
    hyperparameters hold the settings the model reads as complete plain dicts."""
    typed = PolicyModule(
        node_dim=4,
        graph=GraphEncoderSettings(variant="topk", k=2, hidden_channels=16),
        diffusion=DiffusionHeadSettings(width=32, heads=2),
    )
    plain = PolicyModule(
        node_dim=4,
        graph={"variant": "topk", "k": 2, "hidden_channels": 16},  # type: ignore[arg-type]
        head_kwargs={"width": 32, "heads": 2},
    )
    assert dict(typed.hparams) == dict(plain.hparams)
    assert (
        typed.hparams["graph"]
        == GraphEncoderSettings(variant="topk", k=2, hidden_channels=16).to_dict()
    )
    assert typed.hparams["diffusion"] == DiffusionHeadSettings(width=32, heads=2).to_dict()
    for unread in ("image", "pointcloud", "bc_transformer", "encoder", "head_kwargs"):
        assert typed.hparams[unread] is None, unread
    assert str(typed.policy) == str(plain.policy)
    assert typed.policy.state_dict().keys() == plain.policy.state_dict().keys()
    # Baselines: the older `encoder` dict goes to the settings its observation reads.
    old = PolicyModule(
        observation="image_pointcloud",
        encoder={"image": {"out_channels": 32}, "points": {"out_channels": 32, "num_patches": 8}},
    )
    new = PolicyModule(
        observation="image_pointcloud",
        image=ImageEncoderSettings(out_channels=32),
        pointcloud=PointCloudEncoderSettings(out_channels=32, num_patches=8),
    )
    assert dict(old.hparams) == dict(new.hparams) and new.hparams["graph"] is None
    assert str(old.policy) == str(new.policy)


def _older_form(hparams: dict) -> dict:  # type: ignore[type-arg]
    """Hyperparameters as checkpoints held them before the typed settings: partial plain
    dicts under ``graph``, ``encoder`` and ``head_kwargs``."""
    old = {k: v for k, v in hparams.items() if k not in SETTINGS_KEYS}
    defaults = GraphEncoderSettings().to_dict()
    old["graph"] = {k: v for k, v in hparams["graph"].items() if v != defaults[k]}
    old["encoder"] = None
    old["head_kwargs"] = hparams[hparams["head"]]
    return old


def test_checkpoints_of_the_older_form_still_load(dm, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(0)
    module = tiny_module(dm)
    ckpt = tmp_path / "old.ckpt"
    old = _older_form(dict(module.hparams))
    assert "diffusion" not in old and old["graph"]["hidden_channels"] == 32
    torch.save({"hyper_parameters": old, "state_dict": module.state_dict()}, ckpt)
    obs = tiny_observation(7, 3)
    live = AgentFactory(dict(module.hparams), module.state_dict())()
    loaded = load_agent(str(ckpt))  # weights_only: the older form is plain data too
    live.reset()
    loaded.reset()
    np.testing.assert_array_equal(live.plan(obs)[0], loaded.plan(obs)[0])
    # Resuming from it with the same settings is accepted, with others refused by name.
    module.on_load_checkpoint({"hyper_parameters": old})
    other = {**old, "head_kwargs": {**old["head_kwargs"], "decoder_layers": 2}}
    with pytest.raises(ValueError, match=r"other settings \(diffusion: checkpoint .*"):
        module.on_load_checkpoint({"hyper_parameters": other})


def test_model_names() -> None:
    assert PolicyModule(node_dim=4).model_name == "sir"
    assert PolicyModule(node_dim=4, graph={"variant": "none"}).model_name == "fc_graph"
    bc = PolicyModule(node_dim=4, head="bc_transformer", head_kwargs={"width": 32})
    assert bc.model_name == "sir+bc"
    from sir_pyg.training.module import model_name

    # The own pre-trained image row is told apart from the ResNet18 image row.
    own = {"backbone": "crop_encoder", "pretrained": "crop.pt"}
    assert model_name({"observation": "image", "image": own}) == "image_own"
    assert model_name({"observation": "image_film", "image": own, "head": "bc_transformer"}) == (
        "image_film_own+bc"
    )
    assert model_name({"observation": "image", "image": {"backbone": "resnet18"}}) == "image"
    assert model_name({"observation": "image", "image": None}) == "image"


def test_optimizer_is_fused_adamw_and_steps_like_the_per_tensor_loop(dm, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(0)
    module = tiny_module(dm)
    t = trainer(tmp_path, 1, max_steps=1, gradient_clip_val=1.0)
    t.fit(module, datamodule=dm)
    opt = t.optimizers[0]
    assert isinstance(opt, torch.optim.AdamW) and opt.defaults["fused"] is True
    # Under Lightning's mixed precision, which refuses gradient clipping with a fused
    # optimizer, the per-tensor loop is kept (this fit would raise otherwise).
    t16 = trainer(tmp_path / "bf16", 1, max_steps=1, gradient_clip_val=1.0, precision="bf16-mixed")
    t16.fit(tiny_module(dm), datamodule=dm)
    assert not t16.optimizers[0].defaults["fused"]
    # The fused update equals PyTorch's reference loop on the same gradients.
    params = [p for p in module.parameters() if p.requires_grad]
    start = [p.detach().clone() for p in params]
    ref = [p.detach().clone().requires_grad_(True) for p in params]
    gen = torch.Generator().manual_seed(1)
    for a, b in zip(params, ref):
        a.grad = torch.randn(a.shape, generator=gen)
        b.grad = a.grad.clone()
    hp = {k: opt.defaults[k] for k in ("lr", "betas", "eps", "weight_decay")}
    fused = torch.optim.AdamW(params, **hp, fused=True)
    loop = torch.optim.AdamW(ref, **hp, foreach=False)
    for _ in range(3):
        fused.step()
        loop.step()
    for a, b in zip(params, ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert all(not torch.equal(a, s0) for a, s0 in zip(params, start))


@pytest.mark.slow
def test_ddp_two_cpu_processes(dm, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Lightning's DDP plumbing with two CPU processes (gloo): unchanged module code."""
    module = tiny_module(dm)
    t = L.Trainer(
        max_epochs=1,
        accelerator="cpu",
        devices=2,
        strategy="ddp_spawn",
        default_root_dir=str(tmp_path),
        enable_progress_bar=False,
        enable_model_summary=False,
        logger=False,
        enable_checkpointing=False,
    )
    t.fit(module, datamodule=dm)
    assert t.state.finished
