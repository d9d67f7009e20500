"""Tests for sir_pyg.pretrain.segmenter: the labelled views of a demo file, and the training
loop end to end on a tiny generated file (resumable, idempotent, settings enforced)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_DEMOS, TINY_STEPS, tiny_observation

from sir_pyg.data.hdf5 import DemoReader, DemoWriter
from sir_pyg.data.transforms.predicted_instances import PredictedInstances
from sir_pyg.encoders.checkpoint import read_checkpoint
from sir_pyg.encoders.instance_segmenter import load_segmenter
from sir_pyg.pretrain import segmenter as seg_module
from sir_pyg.pretrain.segmenter import (
    SegmentationFrames,
    SegmenterTraining,
    pixel_iou,
    resume_path,
    train_segmenter,
)

NAMES = ("table", "robot", "gripper", "cube_0", "cube_1", "cube_2")
#: Two epochs of three steps of four views on the tiny file (3 demos × 2 steps × 2 cameras).
TINY = SegmenterTraining(every=7, epochs=2, batch_size=4, val_fraction=0.0)


# One torch thread for these small networks (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_frames_hold_every_view_and_its_label_target(tiny_demo_file: Path):
    data = SegmentationFrames(tiny_demo_file, every=5, progress=False)
    per_demo = len(range(0, TINY_STEPS, 5))
    assert len(data) == TINY_DEMOS * per_demo * 2 and data.image_size == (48, 48)
    assert data.labels == NAMES  # the file's names, by first appearance
    assert data.camera_names == ["agentview_left", "agentview_right"]
    with DemoReader(tiny_demo_file) as reader:
        obs = reader.observation("demo_1", 10)
    i = int(((data.demo_index == 1) & (data.steps == 10) & (data.camera_index == 1)).nonzero())
    frame = obs.cameras["agentview_right"]
    assert torch.equal(data.rgb[i], torch.from_numpy(frame.rgb))
    assert frame.segmentation is not None
    want = np.vectorize(lambda k: 0 if k == 0 else NAMES.index(obs.id_to_name[k]) + 1)(
        frame.segmentation
    )
    assert torch.equal(data.target[i].long(), torch.from_numpy(want))
    assert data.depth.dtype == torch.float16
    rgb, depth, target = data[i]
    assert rgb.shape == (48, 48, 3) and depth.shape == target.shape == (48, 48)
    assert int(data.class_pixels().sum()) == len(data) * 48 * 48
    assert "6 labels" in repr(data)


def test_frames_with_given_labels(tiny_demo_file: Path):
    labels = ("cube_2", "cube_1", "cube_0", "gripper", "robot", "table", "cube_9")
    data = SegmentationFrames(tiny_demo_file, every=7, labels=labels, progress=False)
    assert data.labels == labels
    assert int(data.class_pixels()[7]) == 0  # a label the file never shows
    with pytest.raises(ValueError, match=r"instance 'cube_0', which is not in `labels`"):
        SegmentationFrames(tiny_demo_file, every=7, labels=NAMES[:3], progress=False)
    with pytest.raises(ValueError, match="without repeats"):
        SegmentationFrames(tiny_demo_file, labels=["a", "a"], progress=False)
    with pytest.raises(ValueError, match="every"):
        SegmentationFrames(tiny_demo_file, every=0, progress=False)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SegmentationFrames(tiny_demo_file.parent / "none.hdf5", progress=False)


def test_a_frame_budget_widens_the_stride_and_keeps_every_demo(tiny_demo_file: Path):
    full = SegmentationFrames(tiny_demo_file, every=2, progress=False)
    per_demo = len(range(0, TINY_STEPS, 2))
    assert full.every == 2 and len(full) == TINY_DEMOS * per_demo * 2
    budget = TINY_DEMOS * per_demo // 2
    data = SegmentationFrames(tiny_demo_file, every=2, max_frames=budget, progress=False)
    # The smallest multiple of 2 whose steps fit the budget; every demo still gives views.
    fits = [
        k
        for k in range(2, TINY_STEPS + 2, 2)
        if TINY_DEMOS * len(range(0, TINY_STEPS, k)) <= budget
    ]
    stride = fits[0]
    assert data.every == stride > 2
    assert len(data) == TINY_DEMOS * len(range(0, TINY_STEPS, stride)) * 2 <= 2 * budget
    assert sorted(set(data.demo_index.tolist())) == list(range(TINY_DEMOS))
    assert set(data.steps.tolist()) == set(range(0, TINY_STEPS, stride))
    assert f"every={stride}" in repr(data)
    unbounded = SegmentationFrames(tiny_demo_file, every=2, max_frames=10**6, progress=False)
    assert unbounded.every == 2 and torch.equal(unbounded.target, full.target)
    with pytest.raises(ValueError, match=r"max_frames must be a positive int, got 0"):
        SegmentationFrames(tiny_demo_file, max_frames=0, progress=False)


def test_a_name_given_to_two_instances_is_refused(tmp_path: Path):
    obs = tiny_observation(0, 0)
    twice = dataclasses.replace(obs, id_to_name={**obs.id_to_name, 5: "cube_0"})
    path = tmp_path / "twice.hdf5"
    with DemoWriter(path) as writer:
        writer.append_demo([twice], np.zeros((1, 7), np.float32))
    with pytest.raises(ValueError, match=r"names \['cube_0'\] more than once"):
        SegmentationFrames(path, progress=False)


def test_settings_are_checked():
    for kwargs, key in (
        ({"epochs": 0}, "epochs"),
        ({"lr": -1.0}, "lr"),
        ({"batch_size": True}, "batch_size"),
        ({"arch": "fcn"}, "arch"),
        ({"stem_stride": 4}, "stem_stride"),
        ({"val_fraction": 1.0}, "val_fraction"),
        ({"flip": "yes"}, "flip"),
        ({"seed": -1}, "seed"),
        ({"max_frames": 0}, "max_frames"),
    ):
        with pytest.raises(ValueError, match=rf"segmenter\.{key}"):
            SegmenterTraining(**kwargs)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory, tiny_demo_file: Path) -> Path:
    out = tmp_path_factory.mktemp("segmenter") / "segmenter.pt"
    torch.manual_seed(123)  # the run seeds itself: this must not matter
    return train_segmenter(tiny_demo_file, out, TINY, progress=False)


def test_training_runs_end_to_end_and_records_its_settings(trained: Path, tiny_demo_file: Path):
    meta = read_checkpoint(trained)["meta"]
    assert meta["training"]["settings"] == dataclasses.asdict(TINY)
    assert meta["training"]["cameras"] is None and meta["training"]["labels"] is None
    assert meta["data"]["views"] == 12 and meta["data"]["image_size"] == [48, 48]
    assert meta["data"]["every"] == TINY.every  # no frame budget
    assert meta["steps"] == 2 * 3
    assert set(meta["val_iou"]) <= set(NAMES) and 0 <= meta["val_miou"] <= 1
    assert not resume_path(trained).exists()
    segmenter = load_segmenter(trained, labels=NAMES)
    with DemoReader(tiny_demo_file) as reader:
        obs = reader.observation("demo_0", 3)
    views = PredictedInstances(segmenter, min_confidence=0.0, min_pixels=1)(obs)
    assert set(views) == {"agentview_left", "agentview_right"}
    for view in views.values():
        assert set(view["names"]) <= set(NAMES)
    # from the checkpoint path: an inference copy (BatchNorms folded), the label set checked
    by_path = PredictedInstances(str(trained), labels=NAMES, min_confidence=0.0, min_pixels=1)
    assert str(trained) in repr(by_path)
    assert set(by_path(obs)) == set(views)
    with pytest.raises(ValueError, match="expected vocabulary"):
        PredictedInstances(trained, labels=NAMES[:-1])


def test_pixel_iou_by_hand(trained: Path, tiny_demo_file: Path, monkeypatch: pytest.MonkeyPatch):
    data = SegmentationFrames(tiny_demo_file, every=7, progress=False)
    segmenter = load_segmenter(trained)
    index = torch.tensor([0])
    target = data.target[0]
    # predict the truth except for table pixels, predicted as robot
    pred = torch.where(target == 1, 2, target)
    from sir_pyg.encoders.instance_segmenter import Segmentation

    monkeypatch.setattr(
        segmenter,
        "segment",
        lambda rgb, depth: Segmentation(pred.unsqueeze(0), torch.zeros(1, 7, 48, 48)),
    )
    iou = pixel_iou(segmenter, data, index)
    table, robot = int((target == 1).sum()), int((target == 2).sum())
    assert iou["table"] == 0.0
    assert iou["robot"] == pytest.approx(robot / (robot + table))
    assert all(iou[n] == 1.0 for n in NAMES[2:] if (target == NAMES.index(n) + 1).any())


def test_an_existing_output_with_the_same_settings_is_kept(
    trained: Path, tiny_demo_file: Path, monkeypatch: pytest.MonkeyPatch
):
    stamp = trained.stat().st_mtime_ns

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("read the demos although the output is complete")

    monkeypatch.setattr(seg_module, "SegmentationFrames", refuse)
    assert train_segmenter(tiny_demo_file, trained, TINY, progress=False) == trained
    assert trained.stat().st_mtime_ns == stamp
    other = dataclasses.replace(TINY, epochs=3)
    with pytest.raises(ValueError, match=r"other settings \(segmenter\.epochs: 2 \(stored\) vs 3"):
        train_segmenter(tiny_demo_file, trained, other, progress=False)
    with pytest.raises(ValueError, match=r"cameras: None \(stored\) vs \['agentview_left'\]"):
        train_segmenter(tiny_demo_file, trained, TINY, cameras=["agentview_left"])


def test_a_killed_run_resumes_from_its_last_epoch_and_ends_as_an_uninterrupted_one(
    trained: Path, tiny_demo_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    out = tmp_path / "killed.pt"
    save = seg_module.atomic_torch_save
    saved: list[int] = []

    def save_then_die(payload: dict, path: Path) -> None:
        save(payload, path)
        saved.append(payload["epoch"])
        raise KeyboardInterrupt  # killed right after the first epoch's state is written

    monkeypatch.setattr(seg_module, "atomic_torch_save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train_segmenter(tiny_demo_file, out, TINY, progress=False)
    assert saved == [1] and resume_path(out).exists() and not out.exists()
    monkeypatch.setattr(seg_module, "atomic_torch_save", save)

    # a resume file of other settings is refused, naming them
    with pytest.raises(ValueError, match=r"resume file .* other settings .*segmenter\.lr"):
        train_segmenter(tiny_demo_file, out, dataclasses.replace(TINY, lr=1e-3), progress=False)

    started: list[int] = []
    bar = seg_module.progress_bar

    def record_bar(total: int, desc: str, **kwargs: object):  # type: ignore[no-untyped-def]
        if desc == "segmenter training":
            started.append(int(kwargs.get("initial", 0)))  # type: ignore[call-overload]
        return bar(total, desc, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(seg_module, "progress_bar", record_bar)
    train_segmenter(tiny_demo_file, out, TINY, progress=False)
    assert started == [3]  # one epoch of 3 steps was done
    assert not resume_path(out).exists()
    got = read_checkpoint(out)["state_dict"]
    want = read_checkpoint(trained)["state_dict"]
    assert got.keys() == want.keys()
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=1e-5, atol=1e-6, msg=key)
