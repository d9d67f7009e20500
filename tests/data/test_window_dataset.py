"""Tests for the demo window dataset (cache, windows, goals) and the data module."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from sir_pyg.data.datamodule import DemoDataModule, split_demos
from sir_pyg.data.hdf5 import DemoReader, DemoWriter
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.window_dataset import DemoWindowDataset, action_chunk
from sir_pyg.text import HashingTextEncoder

STEPS = 7
CONFIG = SceneGraphConfig(
    modalities=("label", "box"),
    cameras=("left", "right"),
    labels=("table", "robot", "gripper", "cube"),
    aliases={f"cube_{i}": "cube" for i in range(9)},
)


def write_demos(path: Path, num_demos: int = 4, start: int = 0) -> None:
    with DemoWriter(path) as writer:
        for demo in range(start, start + num_demos):
            steps = [synthetic_observation(seed=demo, num_objects=3, size=48) for _ in range(STEPS)]
            actions = np.random.default_rng(demo).normal(size=(STEPS, 4)).astype(np.float32)
            writer.append_demo(steps, actions, np.zeros((STEPS, 2)))


@pytest.fixture()
def demo_file(tmp_path: Path) -> Path:
    path = tmp_path / "demos.hdf5"
    write_demos(path)
    return path


def make(path: Path, config: SceneGraphConfig = CONFIG, **kw: object) -> DemoWindowDataset:
    return DemoWindowDataset(
        path, config, text_encoder=HashingTextEncoder(32), progress=False, **kw
    )


def test_action_chunk_pads_with_last_action_and_masks() -> None:
    actions = np.arange(12, dtype=np.float32).reshape(6, 2)
    window, valid = action_chunk(actions, 4, 4)
    np.testing.assert_array_equal(window, [[8, 9], [10, 11], [10, 11], [10, 11]])
    np.testing.assert_array_equal(valid, [True, True, False, False])
    window, valid = action_chunk(actions, 0, 3)
    np.testing.assert_array_equal(window, actions[:3])
    assert valid.all()


@pytest.mark.parametrize("fusion", [False, True])
def test_sample_fields_leave_the_transform_output_alone(fusion: bool) -> None:
    from torch_geometric.data import Data

    from sir_pyg.data.window_dataset import with_sample_fields

    def graph() -> Data:
        g = Data(x=torch.randn(3, 5), edge_index=torch.tensor([[0, 1], [1, 2]]))
        if fusion:
            g.present = torch.ones(3, 2, dtype=torch.bool)
        return g

    out = graph() if fusion else {"left": graph(), "right": graph()}
    before = {k: dict(g.items()) for k, g in ({"fusion": out} if fusion else out).items()}
    goal, proprio = torch.arange(4.0), np.arange(3, dtype=np.float64)
    action, valid = np.ones((10, 2), np.float32), np.arange(10) < 7
    sample = with_sample_fields(out, fusion, goal, proprio, action, valid, step=5)
    views = {"fusion": sample} if fusion else sample
    for cam, g in views.items():
        assert torch.equal(g.goal, goal.view(1, 4)) and g.proprio.dtype == torch.float32
        assert g.proprio.tolist() == [[0.0, 1.0, 2.0]] and g.action.shape == (1, 10, 2)
        assert g.action_mask.tolist() == [valid.tolist()] and g.step.tolist() == [5]
        assert "present" not in g and torch.equal(g.x, before[cam]["x"])
    for cam, g in ({"fusion": out} if fusion else out).items():  # the input is untouched
        assert set(g.keys()) == set(before[cam])
        assert all(g[k] is v for k, v in before[cam].items())


def test_windows_hold_the_graph_actions_and_goal(demo_file: Path) -> None:
    ds = make(demo_file, chunk=5)
    assert len(ds) == 4 * STEPS
    encoder = HashingTextEncoder(32)
    with DemoReader(demo_file) as reader:
        for idx in (0, STEPS - 1, 2 * STEPS + 3):
            sample = ds[idx]
            assert set(sample) == {"left", "right"}
            demo = ds.demos[int(ds.demo_of_sample[idx])]
            t = int(ds.steps[idx])
            want, valid = action_chunk(np.asarray(reader.actions(demo)), t, 5)
            meta = reader.episode_meta(demo)
            for g in sample.values():
                assert g.action.shape == (1, 5, 4) and g.action_mask.shape == (1, 5)
                torch.testing.assert_close(g.action[0], torch.from_numpy(want))
                assert g.action_mask[0].tolist() == valid.tolist()
                torch.testing.assert_close(g.goal, encoder.encode([meta.instruction]))
                assert int(g.step) == t
                assert g.x.shape[1] == CONFIG.node_dim and g.edge_attr.shape[1] == CONFIG.edge_dim


def test_repeated_access_gives_equal_fresh_copies(demo_file: Path) -> None:
    from torch_geometric.data import Data
    from torch_geometric.data.separate import separate

    ds = make(demo_file, chunk=5)
    first = ds[3]
    data, slices = ds._storage["left"]
    reference = separate(Data, data, 3, slices, decrement=False)
    first["left"].x = torch.zeros(1)  # setting a field on a sample ...
    first["left"].extra = 1
    again = ds[3]  # ... never reaches the dataset
    assert again["left"] is not first["left"]
    assert set(again["left"].keys()) == set(reference.keys())
    for key in reference.keys():  # noqa: SIM118 (iterating a Data yields (key, value) pairs)
        want, got = reference[key], again["left"][key]
        assert torch.equal(want, got) if isinstance(want, torch.Tensor) else want == got
    data, slices = ds._storage["right"]
    assert torch.equal(ds[4]["right"].x, separate(Data, data, 4, slices, decrement=False).x)


def test_cache_is_reused_and_rebuilt_on_change(demo_file: Path, monkeypatch) -> None:
    first = make(demo_file)
    assert first.cache_file.is_file()

    def boom(self, progress):  # type: ignore[no-untyped-def]
        raise AssertionError("reprocessed although the cache is valid")

    with monkeypatch.context() as m:
        m.setattr(DemoWindowDataset, "_process", boom)
        again = make(demo_file)
        assert again.cache_file == first.cache_file and len(again) == len(first)
    fusion = make(demo_file, SceneGraphConfig(**{**CONFIG.__dict__, "views": "fusion"}))
    assert fusion.cache_file != first.cache_file and fusion.fusion
    assert make(demo_file, chunk=3).cache_file != first.cache_file
    write_demos(demo_file, num_demos=1, start=9)  # the source changed: new key, new samples
    grown = make(demo_file)
    assert grown.cache_file != first.cache_file and len(grown) == 5 * STEPS


def test_cache_key_follows_the_resolved_encoder_precision(tmp_path: Path) -> None:
    from sir_pyg.encoders import ResNet8, save_encoder
    from sir_pyg.encoders.inference import resolve_precision

    crop = str(save_encoder(ResNet8(embedding_dim=4, widths=(8, 8, 8)), tmp_path / "c.pt"))

    def key(mods: tuple[str, ...], precision: str) -> str:
        cfg = {**CONFIG.__dict__, "modalities": mods, "encoder_precision": precision}
        cfg.update(crop_encoder=crop, crop_dim=4)
        return SceneGraphConfig(**cfg).digest()

    with_crop = ("box", "crop")
    assert key(with_crop, "float32") != key(with_crop, "bfloat16")
    resolved = "bfloat16" if resolve_precision("auto") is torch.bfloat16 else "float32"
    assert key(with_crop, "auto") == key(with_crop, resolved)
    # without an encoder the setting changes nothing (label+box caches keep their keys)
    assert key(("label", "box"), "float32") == key(("label", "box"), "bfloat16")
    with pytest.raises(ValueError, match="encoder_precision"):
        SceneGraphConfig(encoder_precision="fp8")


def test_killed_build_leaves_no_loadable_cache(demo_file: Path, monkeypatch) -> None:
    real_save = torch.save

    def dying_save(obj, f, *args, **kwargs):  # type: ignore[no-untyped-def]
        real_save({"partial": True}, f)
        raise KeyboardInterrupt("killed mid-write")

    with monkeypatch.context() as m:
        m.setattr(torch, "save", dying_save)
        with pytest.raises(KeyboardInterrupt):
            make(demo_file)
    cache_dir = demo_file.with_suffix(".cache")
    assert not list(cache_dir.glob("*.pt"))  # only a temp file may remain, never the cache
    ds = make(demo_file)  # the next build succeeds
    assert len(ds) == 4 * STEPS


def test_missing_file_and_bad_window_args(tmp_path: Path, demo_file: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        make(tmp_path / "nope.hdf5")
    with pytest.raises(ValueError, match="chunk"):
        make(demo_file, chunk=0)


def _assert_same_samples(a: DemoWindowDataset, b: DemoWindowDataset, exact: bool) -> None:
    assert (a.demos, a.views, len(a)) == (b.demos, b.views, len(b))
    assert torch.equal(a.demo_of_sample, b.demo_of_sample) and torch.equal(a.steps, b.steps)
    for i in range(len(a)):
        for cam in a.views:
            x, y = a.get_view(cam, i), b.get_view(cam, i)
            assert x.keys() == y.keys()
            for key, value in x.items():
                if isinstance(value, torch.Tensor):
                    assert value.dtype == y[key].dtype, (i, cam, key)
                    if exact or not value.is_floating_point():
                        assert torch.equal(value, y[key]), (i, cam, key)
                    else:  # the crop encoder ran at another thread count there
                        torch.testing.assert_close(value, y[key], rtol=1e-5, atol=1e-6)
                else:
                    assert value == y[key], (i, cam, key)


def test_build_workers_build_the_same_cache(tmp_path: Path) -> None:
    from sir_pyg.encoders import ResNet8, save_encoder

    # Long demos: each worker result holds thousands of tensors.
    demo_file = tmp_path / "long.hdf5"
    with DemoWriter(demo_file) as writer:
        for demo in range(3):
            steps = [synthetic_observation(seed=demo, num_objects=3, size=48)] * 60
            writer.append_demo(steps, np.random.default_rng(demo).normal(size=(60, 4)))

    crop = str(save_encoder(ResNet8(embedding_dim=4, widths=(8, 8, 8)), tmp_path / "c.pt"))
    with_crop = SceneGraphConfig(
        **{**CONFIG.__dict__, "modalities": ("box", "crop"), "crop_encoder": crop, "crop_dim": 4}
    )
    for config, exact in ((CONFIG, True), (with_crop, False)):
        here = make(demo_file, config, cache_dir=tmp_path / f"here{exact}")
        pooled = make(demo_file, config, cache_dir=tmp_path / f"pool{exact}", build_workers=2)
        # the worker count is not part of the key: either build serves the other
        assert pooled.cache_file.name == here.cache_file.name
        _assert_same_samples(here, pooled, exact)


def write_with_blank_frame(path: Path, num_demos: int, blank_demo: int) -> Path:
    """Demos of 4 steps whose actions are the demo's index; in ``blank_demo`` nothing is
    visible at step 3, so the transform refuses that frame."""
    with DemoWriter(path) as writer:
        for demo in range(num_demos):
            steps = [synthetic_observation(seed=demo, num_objects=3, size=48) for _ in range(4)]
            if demo == blank_demo:
                for frame in steps[3].cameras.values():
                    frame.segmentation[:] = 0
            writer.append_demo(steps, np.full((4, 4), demo, np.float32))
    return path


@pytest.mark.parametrize("workers", [0, 1])
def test_bad_frame_names_file_demo_and_step(tmp_path: Path, workers: int) -> None:
    path = write_with_blank_frame(tmp_path / "demos.hdf5", num_demos=3, blank_demo=2)
    where = rf"{path} demo_2 step 3: .*no instance is visible in any of the cameras"
    with pytest.raises(ValueError, match=where):
        make(path, build_workers=workers)
    assert not list(path.with_suffix(".cache").glob("*.pt"))


@pytest.mark.parametrize("workers", [0, 1])
def test_skip_bad_demos_leaves_them_out_and_lists_them(tmp_path: Path, workers: int) -> None:
    path = write_with_blank_frame(tmp_path / "demos.hdf5", num_demos=4, blank_demo=1)
    with h5py.File(path, "r+") as f:  # demo_3's actions damaged after writing
        f["data/demo_3/actions"][2, 1] = np.nan
    with pytest.raises(ValueError, match=rf"{path}: demo_3 'actions' has 1 non-finite"):
        make(path, build_workers=workers)  # without the flag the first bad demo stops it
    with pytest.warns(UserWarning, match=r"2 bad demo\(s\) left out \(skip_bad_demos\)"):
        ds = make(path, build_workers=workers, skip_bad_demos=True)
    assert ds.demos == ["demo_0", "demo_2"] and len(ds) == 8
    assert list(ds.skipped_demos) == ["demo_1", "demo_3"]
    assert "no instance is visible" in ds.skipped_demos["demo_1"]
    assert "non-finite" in ds.skipped_demos["demo_3"]
    # the kept demos' samples carry their own actions
    for i in range(len(ds)):
        demo = int(ds.demos[int(ds.demo_of_sample[i])].rsplit("_", 1)[1])
        assert (ds[i]["left"].action == demo).all()
    # the cache is reloaded with its list; a build without the flag has its own key
    with pytest.warns(UserWarning, match="2 bad demo"):
        again = make(path, skip_bad_demos=True)
    assert again.cache_file == ds.cache_file and again.skipped_demos == ds.skipped_demos
    # the data module passes the setting on, and splits only the kept demos
    dm = DemoDataModule(
        str(path), CONFIG, text_encoder="hashing", val_fraction=0.5, skip_bad_demos=True
    )
    with pytest.warns(UserWarning, match="2 bad demo"):
        dm.setup()
    assert sorted(dm.train_demos + dm.val_demos) == ["demo_0", "demo_2"]


def test_bad_build_workers(demo_file: Path) -> None:
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="build_workers"):
            make(demo_file, build_workers=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="build_timeout"):
        make(demo_file, build_timeout=0)


def test_a_demo_whose_build_worker_dies_twice_stops_the_build_naming_it(
    demo_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With stand-in worker functions (standard library only: quick to start) that kill
    their worker on demo_1: it is retried once, then the build fails naming the demo and
    caches nothing."""
    import _pool_jobs

    from sir_pyg.data import window_dataset

    monkeypatch.setattr(window_dataset, "_init_build_worker", _pool_jobs.noop_init)
    monkeypatch.setattr(window_dataset, "_build_demo", _pool_jobs.demo_or_die)
    where = (
        rf"{demo_file}: a scene-graph build worker died while processing demo_1 \(killed by "
        r"signal SIGKILL; killed by signal SIGKILL; killed, or out of memory\?\); nothing was "
        "cached"
    )
    with pytest.raises(RuntimeError, match=where):
        make(demo_file, build_workers=2)
    assert not list(demo_file.with_suffix(".cache").glob("*.pt"))


def test_split_demos_is_disjoint_seeded_and_nonempty() -> None:
    demos = [f"demo_{i}" for i in range(10)]
    train, val = split_demos(demos, 0.2, seed=1)
    assert len(val) == 2 and not set(train) & set(val) and set(train) | set(val) == set(demos)
    assert split_demos(demos, 0.2, seed=1) == (train, val)
    assert split_demos(demos[:2], 0.01, 0)[1] and split_demos(demos[:1], 0.5, 0) == (demos[:1], [])
    with pytest.raises(ValueError, match="val_fraction"):
        split_demos(demos, 1.0, 0)


def _first(batch: Batch | dict[str, Batch]) -> Batch:
    return next(iter(batch.values())) if isinstance(batch, dict) else batch


@pytest.mark.parametrize("views", ["split", "fusion"])
def test_datamodule_batches_and_stats(demo_file: Path, views: str) -> None:
    config = SceneGraphConfig(**{**CONFIG.__dict__, "views": views})
    dm = DemoDataModule(
        str(demo_file), config, text_encoder="hashing", batch_size=5, val_fraction=0.25
    )
    dm.setup()
    assert len(dm.val_demos) == 1 and not set(dm.train_demos) & set(dm.val_demos)
    batch = next(iter(dm.train_dataloader()))
    graphs = batch if isinstance(batch, dict) else {"fusion": batch}
    for g in graphs.values():
        assert isinstance(g, Batch) and g.num_graphs == 5
        assert g.x.shape[1] == dm.node_dim and g.edge_attr.shape[1] == dm.edge_dim
        assert g.goal.shape == (5, dm.goal_dim) and g.action.shape == (5, 10, dm.action_dim)
        assert g.k.shape == (5,) and g.relevant.dtype == torch.bool
    assert dm.dataset is not None
    val_windows = sum(_first(b).num_graphs for b in dm.val_dataloader())
    assert val_windows == len(dm.dataset.indices_of_demos(dm.val_demos)) == STEPS
    with DemoReader(demo_file) as reader:
        train = np.concatenate([reader.actions(d) for d in dm.train_demos])
    assert dm.action_stats is not None
    torch.testing.assert_close(dm.action_stats.mean, torch.from_numpy(train.mean(0)))
    torch.testing.assert_close(dm.action_stats.max, torch.from_numpy(train.max(0)))
