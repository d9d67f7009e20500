"""Training the RGB-D segmenter (:class:`~sir_pyg.encoders.instance_segmenter.InstanceSegmenter`)
on the suite's own renders: the demo files hold RGB, depth and the simulator's instance
segmentation with its ``id_to_name`` table, i.e. labelled images for free.

As the crop encoders are pre-trained (:mod:`sir_pyg.pretrain`), the frames are every
``every``-th step of every demo, split by demo into training and validation demos.
:func:`train_segmenter` is a plain torch loop (AdamW, warm-up then cosine learning rate,
class-weighted cross-entropy) that is

- **resumable**: after every epoch the model, the optimiser and the epoch are written to
  ``<output stem>.resume.pt`` beside the output (renamed into place); a killed run starts
  again from there, and since every epoch's shuffle and flips are seeded by
  ``(seed, epoch)`` the result equals an uninterrupted run's;
- **idempotent**: an existing output whose stored settings equal the requested ones is
  returned as it is; one trained with other settings is refused, naming them.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from sir_pyg.data.datamodule import split_demos
from sir_pyg.data.hdf5 import DemoReader
from sir_pyg.data.observation import validate_observation
from sir_pyg.encoders.checkpoint import atomic_torch_save, read_checkpoint
from sir_pyg.encoders.instance_segmenter import (
    SEGMENTER_ARCHS,
    InstanceSegmenter,
    save_segmenter,
)
from sir_pyg.pretrain._frames import check_demo_file, check_every
from sir_pyg.progress import progress_bar
from sir_pyg.safe_load import load_torch_file

__all__ = [
    "SegmentationFrames",
    "SegmenterTraining",
    "pixel_iou",
    "resume_path",
    "train_segmenter",
]

#: The config key the settings would sit under (beside ``pretrain:``).
KEY = "segmenter"
#: Format tag of the resume file.
_RESUME_FORMAT = "sir_pyg.segmenter.resume/1"


class SegmentationFrames(Dataset):
    r"""Every camera view of every :obj:`every`-th step of every demo of a demo file, with
    its per-pixel label target, held in memory.

    The target of a pixel is ``1 + labels.index(name)`` of the instance the simulator's
    segmentation shows there (``0``: background). The labels are :obj:`labels` when
    given, else the instance names of the file's ``id_to_name`` tables in order of first
    appearance (demo by demo, by instance id). In the embedded suite a name is one
    instance of a scene; a demo whose ``id_to_name`` repeats a name is refused, since one
    label would then stand for several instances.

    Args:
        path (str or os.PathLike): The demo file (depth, instance segmentation,
            ``id_to_name`` in ``ep_meta``).
        cameras (list[str], optional): Cameras to read. (default: :obj:`None`, all)
        every (int, optional): Use steps ``0, every, 2·every, ...``. (default: :obj:`10`)
        labels (list[str], optional): The label names, in class order.
            (default: :obj:`None`, from the file)
        progress (bool, optional): Show a progress bar while reading. (default: :obj:`True`)
        max_frames (int, optional): Demo steps read at most (each gives one view per
            camera): where :obj:`every` would give more, the stride grows to the smallest
            multiple ``k·every`` that fits, so every demo still contributes and the
            training cost stays bounded as the file grows. :attr:`every` holds the stride
            used. (default: :obj:`None`, no bound)

    Attributes:
        rgb: ``[M, H, W, 3]`` uint8.
        depth: ``[M, H, W]`` float16 metres.
        target: ``[M, H, W]`` classes, uint8 (int16 beyond 255 labels).
        labels: the label names (class ``l`` is ``labels[l - 1]``).
        demos: the file's demo keys; :attr:`demo_index` ``[M]`` indexes it, :attr:`steps`
            ``[M]`` and :attr:`camera_names` / :attr:`camera_index` ``[M]`` say the rest.

    Raises:
        FileNotFoundError: :obj:`path` does not exist.
        ValueError: a bad argument, a name missing from :obj:`labels`, a repeated name, images
            of different sizes, or no frame at all.

    Shapes:
        - **item:** ``(rgb, depth, target)``: uint8 :math:`(H, W, 3)`, float16
          :math:`(H, W)`, long :math:`(H, W)`
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        cameras: Sequence[str] | None = None,
        every: int = 10,
        labels: Sequence[str] | None = None,
        progress: bool = True,
        max_frames: int | None = None,
    ) -> None:
        self.path = check_demo_file(path, type(self).__name__)
        self.cameras = list(cameras) if cameras is not None else None
        check_every(every)
        if max_frames is not None:
            _positive("max_frames", max_frames)
        fixed = labels is not None
        names: list[str] = list(labels) if labels is not None else []
        if fixed and (not names or len(set(names)) != len(names)):
            raise ValueError(f"`labels` must be non-empty names without repeats, got {names}")
        index = {n: i + 1 for i, n in enumerate(names)}
        rgb: list[np.ndarray] = []
        depth: list[np.ndarray] = []
        target: list[np.ndarray] = []
        demo_index: list[int] = []
        steps: list[int] = []
        cams: list[str] = []
        with DemoReader(self.path) as reader:
            self.demos = list(reader.demo_keys)
            lengths = [reader.num_steps(d) for d in self.demos]
            stride = every
            while max_frames is not None and sum(len(range(0, n, stride)) for n in lengths) > (
                max_frames
            ):
                stride += every
            self.every = every = stride
            total = sum(len(range(0, n, every)) for n in lengths)
            bar = progress_bar(total, "segmenter frames", unit="frame", enabled=progress)
            try:
                for i, demo in enumerate(self.demos):
                    table = reader.episode_meta(demo).id_to_name
                    repeated = sorted(
                        {n for n in table.values() if list(table.values()).count(n) > 1}
                    )
                    if repeated:
                        raise ValueError(
                            f"{self.path}: {demo} names {repeated} more than once in its "
                            "id_to_name: a label would stand for several instances"
                        )
                    for name in table.values():
                        if name not in index:
                            if fixed:
                                raise ValueError(
                                    f"{self.path}: {demo} shows instance {name!r}, which is "
                                    f"not in `labels` {names}"
                                )
                            names.append(name)
                            index[name] = len(names)
                    lut = np.zeros(max(table, default=0) + 1, dtype=np.int16)
                    for key, name in table.items():
                        lut[key] = index[name]
                    frames = reader.iter_observations(demo, every, self.cameras, validate=False)
                    for t, obs in zip(range(0, reader.num_steps(demo), every), frames):
                        where = f"{self.path} {demo} step {t}"
                        validate_observation(obs, where, allow_invalid_depth=True)
                        for cam, frame in obs.cameras.items():
                            assert frame.segmentation is not None  # validated
                            rgb.append(frame.rgb)
                            depth.append(frame.depth.astype(np.float16))
                            target.append(lut[frame.segmentation])
                            demo_index.append(i)
                            steps.append(t)
                            cams.append(cam)
                        bar.update(1)
            finally:
                bar.close()
        if not rgb:
            raise ValueError(
                f"{type(self).__name__}: '{self.path}' yields no frame ({len(self.demos)} "
                f"demos, every={every}, cameras={self.cameras})"
            )
        sizes = sorted({im.shape[:2] for im in rgb})
        if len(sizes) > 1:
            raise ValueError(
                f"{type(self).__name__}: '{self.path}' holds images of several sizes {sizes}; "
                "train one segmenter per image size"
            )
        self.labels: tuple[str, ...] = tuple(names)
        self.rgb = torch.from_numpy(np.stack(rgb))
        self.depth = torch.from_numpy(np.stack(depth))
        # Classes in the smallest integer type: an int64 target would be 8× the images.
        small = np.uint8 if len(names) < 2**8 else np.int16
        self.target = torch.from_numpy(np.stack(target).astype(small))
        self.demo_index = torch.tensor(demo_index, dtype=torch.long)
        self.steps = torch.tensor(steps, dtype=torch.long)
        self.camera_names = list(dict.fromkeys(cams))
        self.camera_index = torch.tensor(
            [self.camera_names.index(cam) for cam in cams], dtype=torch.long
        )

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.rgb.size(1)), int(self.rgb.size(2))

    def indices_of_demos(self, demos: Sequence[str]) -> Tensor:
        """Indices ``[K]`` of the views taken from ``demos``."""
        unknown = sorted(set(demos) - set(self.demos))
        if unknown:
            raise ValueError(f"{type(self).__name__}: unknown demos {unknown}")
        wanted = torch.tensor([self.demos.index(d) for d in demos], dtype=torch.long)
        return torch.isin(self.demo_index, wanted).nonzero().view(-1)

    def class_pixels(self, indices: Tensor | None = None) -> Tensor:
        """Pixels per class ``[L + 1]`` of the views ``indices`` (default: all)."""
        target = self.target if indices is None else self.target[indices]
        return torch.bincount(target.reshape(-1), minlength=len(self.labels) + 1)

    def __len__(self) -> int:
        return int(self.rgb.size(0))

    def __getitem__(self, index: int) -> tuple[Tensor, Tensor, Tensor]:
        return self.rgb[index], self.depth[index], self.target[index].long()

    def __repr__(self) -> str:
        h, w = self.image_size
        return (
            f"{type(self).__name__}('{self.path}', {len(self)} views of {h}×{w} from "
            f"{len(self.demos)} demos, every={self.every}, {len(self.labels)} labels)"
        )


def _positive(name: str, value: object, kind: type = int) -> None:
    number = isinstance(value, (kind, int)) and not isinstance(value, bool)
    if not number or not float(value) > 0:  # type: ignore[arg-type]
        raise ValueError(f"{KEY}.{name} must be a positive {kind.__name__}, got {value!r}")


@dataclass(frozen=True)
class SegmenterTraining:
    """Settings of :func:`train_segmenter`; checked when built. Stored in the checkpoint,
    where an existing output is compared with them.

    Args:
        every: use every ``every``-th demo step. (default: ``5``)
        max_frames: demo steps used at most; a larger file is read at a stride of
            ``k·every`` (:class:`SegmentationFrames`), so the training time stays within
            its budget. (default: ``None``, no bound)
        epochs: passes over the training views. (default: ``15``)
        batch_size: views per step. (default: ``16``)
        lr: AdamW peak learning rate. (default: ``3e-3``)
        weight_decay: AdamW weight decay. (default: ``1e-4``)
        warmup_fraction: share of the steps of linear warm-up before the cosine decay.
            (default: ``0.05``)
        arch: the network (:data:`~sir_pyg.encoders.instance_segmenter.SEGMENTER_ARCHS`).
            (default: ``"lraspp_mobilenet_v3_small"``)
        use_depth: RGB-D input (else RGB only). (default: ``True``)
        max_depth: depth (metres) mapped to 1. (default: ``4.0``)
        stem_stride: stride of the first convolution (1 or 2). (default: ``2``)
        class_weighting: weight the cross-entropy of each class by its inverse square-root
            pixel frequency (objects cover ~1 % of an image, the table most of it).
            (default: ``True``)
        flip: flip each batch left-right with probability ½. (default: ``True``)
        val_fraction: share of demos held out for the validation IoU. (default: ``0.1``)
        seed: the seed of the split, initialisation, shuffles and flips. (default: ``0``)
    """

    every: int = 5
    max_frames: int | None = None
    epochs: int = 15
    batch_size: int = 16
    lr: float = 3e-3
    weight_decay: float = 1e-4
    warmup_fraction: float = 0.05
    arch: str = "lraspp_mobilenet_v3_small"
    use_depth: bool = True
    max_depth: float = 4.0
    stem_stride: int = 2
    class_weighting: bool = True
    flip: bool = True
    val_fraction: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("every", "epochs", "batch_size"):
            _positive(name, getattr(self, name))
        if self.max_frames is not None:
            _positive("max_frames", self.max_frames)
        for name in ("lr", "max_depth"):
            _positive(name, getattr(self, name), float)
        for name in ("weight_decay", "warmup_fraction", "val_fraction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise ValueError(f"{KEY}.{name} must be a number >= 0, got {value!r}")
        if self.warmup_fraction >= 1 or self.val_fraction >= 1:
            raise ValueError(f"{KEY}.warmup_fraction and {KEY}.val_fraction must be < 1")
        if self.arch not in SEGMENTER_ARCHS:
            raise ValueError(f"{KEY}.arch must be one of {SEGMENTER_ARCHS}, got {self.arch!r}")
        if self.stem_stride not in (1, 2):
            raise ValueError(f"{KEY}.stem_stride must be 1 or 2, got {self.stem_stride!r}")
        for name in ("use_depth", "class_weighting", "flip"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{KEY}.{name} must be a bool, got {getattr(self, name)!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"{KEY}.seed must be an int >= 0, got {self.seed!r}")


def resume_path(output: str | os.PathLike[str]) -> Path:
    """Where :func:`train_segmenter` keeps the state of an unfinished run for ``output``."""
    out = Path(output)
    return out.with_name(f"{out.stem}.resume.pt")


def _record(
    settings: SegmenterTraining, cameras: Sequence[str] | None, labels: Sequence[str] | None
) -> dict[str, Any]:
    """What identifies a training run (compared with an existing output or resume file)."""
    return {
        "settings": asdict(settings),
        "cameras": list(cameras) if cameras is not None else None,
        "labels": list(labels) if labels is not None else None,
    }


def _differences(stored: object, wanted: dict[str, Any]) -> list[str]:
    if not isinstance(stored, dict):
        return ["(no training record)"]
    out = []
    for key in ("settings", "cameras", "labels"):
        have, want = stored.get(key), wanted[key]
        if key == "settings" and isinstance(have, dict):
            out += [
                f"{KEY}.{k}: {have.get(k)!r} (stored) vs {v!r}"
                for k, v in want.items()
                if have.get(k) != v
            ]
        elif have != want:
            out.append(f"{key}: {have!r} (stored) vs {want!r}")
    return out


def _learning_rate(settings: SegmenterTraining, step: int, total: int) -> float:
    warmup = max(int(settings.warmup_fraction * total), 1)
    if step < warmup:
        return settings.lr * (step + 1) / warmup
    progress = (step - warmup) / max(total - warmup, 1)
    return settings.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * progress)))


def _class_weights(pixels: Tensor) -> Tensor:
    """Inverse square-root frequency, scaled to a mean weight of 1 per training pixel;
    classes absent from the training views get weight 1."""
    freq = pixels.double() / pixels.sum().clamp_min(1)
    weight = torch.where(freq > 0, freq.clamp_min(1e-12).rsqrt(), torch.zeros_like(freq))
    weight = weight / (weight * freq).sum().clamp_min(1e-12)
    return torch.where(freq > 0, weight, torch.ones_like(weight)).float()


def pixel_iou(
    segmenter: InstanceSegmenter, data: SegmentationFrames, indices: Tensor, batch_size: int = 32
) -> dict[str, float]:
    """Per-label pixel IoU (intersection and union summed over the views ``indices``) of
    the segmenter's most probable class; labels absent from both are left out."""
    inter = torch.zeros(segmenter.num_classes, dtype=torch.long)
    union = torch.zeros(segmenter.num_classes, dtype=torch.long)
    for part in indices.split(batch_size):
        seg = segmenter.segment(data.rgb[part], data.depth[part].float())
        pred, gt = seg.label.reshape(-1), data.target[part].reshape(-1).long()
        n = segmenter.num_classes
        both = torch.bincount(gt * n + pred, minlength=n * n).view(n, n)
        tp = both.diagonal()
        inter += tp
        union += both.sum(0) + both.sum(1) - tp
    return {
        name: float(inter[i + 1]) / float(union[i + 1])
        for i, name in enumerate(segmenter.labels)
        if union[i + 1] > 0
    }


@torch.no_grad()
def _recalibrate_batch_norm(
    model: InstanceSegmenter, data: SegmentationFrames, indices: Tensor, batch_size: int
) -> None:
    """Set the BatchNorm running statistics to the averages over the training views
    under the final weights (one pass without gradients): the running means of training
    trail weights that changed up to the last step."""
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not norms:
        return
    momentum = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average over the pass
    model.train()
    try:
        for part in indices.split(batch_size):
            if part.numel() > 1:
                model(model.inputs(data.rgb[part], data.depth[part].float()))
    finally:
        for m, value in zip(norms, momentum):
            m.momentum = value
        model.eval()


def _check_existing(target: Path, record: dict[str, Any]) -> bool:
    """Whether ``target`` is a finished run of ``record`` (raises if it is another one)."""
    if not target.exists():
        return False
    meta = read_checkpoint(target)["meta"]
    if meta.get("class") != InstanceSegmenter.__name__:
        raise ValueError(f"'{target}' holds a {meta.get('class')}, not an InstanceSegmenter")
    diff = _differences(meta.get("training"), record)
    if diff:
        raise ValueError(
            f"segmenter checkpoint '{target}' was trained with other settings ({'; '.join(diff)}); "
            "delete it or choose another output path"
        )
    return True


def train_segmenter(
    data_path: str | os.PathLike[str],
    output: str | os.PathLike[str],
    settings: SegmenterTraining | None = None,
    cameras: Sequence[str] | None = None,
    labels: Sequence[str] | None = None,
    progress: bool = True,
) -> Path:
    """Train an :class:`~sir_pyg.encoders.instance_segmenter.InstanceSegmenter` on the demo
    file's views and write it to ``output`` (:func:`~sir_pyg.encoders.instance_segmenter.
    save_segmenter`); returns ``output``.

    Idempotent and resumable (see the module). The checkpoint's ``meta`` holds the
    training record (``settings``, ``cameras``, ``labels`` as requested), the data
    (path, demos, views, image size) and ``val_iou`` (per-label pixel IoU on the held-out
    demos; on the training views when there is no held-out demo).

    Args:
        data_path: the demo file.
        output: the segmenter checkpoint to write.
        settings: how to train. (default: :obj:`None`, :class:`SegmenterTraining`'s
            defaults)
        cameras: cameras whose views are used. (default: :obj:`None`, all)
        labels: the label names in class order. (default: :obj:`None`, the file's
            instance names; :class:`SegmentationFrames`)
        progress: show progress bars. (default: :obj:`True`)

    Raises:
        FileNotFoundError: the demo file does not exist.
        ValueError: ``output`` or its resume file holds a run with other settings (the
            message names them), or the data is unusable (:class:`SegmentationFrames`).
    """
    settings = settings if settings is not None else SegmenterTraining()
    if not isinstance(settings, SegmenterTraining):
        raise ValueError(f"`settings` must be a SegmenterTraining, got {type(settings).__name__}")
    target = Path(output)
    record = _record(settings, cameras, labels)
    if _check_existing(target, record):
        return target
    data = SegmentationFrames(
        data_path, cameras, settings.every, labels, progress, max_frames=settings.max_frames
    )
    used = sorted(set(data.demo_index.tolist()))
    train_demos, val_demos = split_demos(
        [data.demos[i] for i in used], settings.val_fraction, settings.seed
    )
    train_idx = data.indices_of_demos(train_demos)
    val_idx = data.indices_of_demos(val_demos) if val_demos else train_idx

    with torch.random.fork_rng(devices=[]):  # seeded initialisation, the caller's RNG kept
        torch.manual_seed(settings.seed)
        model = InstanceSegmenter(
            data.labels,
            arch=settings.arch,
            use_depth=settings.use_depth,
            max_depth=settings.max_depth,
            stem_stride=settings.stem_stride,
            image_size=data.image_size,
        )
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay
    )
    weight = _class_weights(data.class_pixels(train_idx)) if settings.class_weighting else None
    n = int(train_idx.numel())
    batch = min(settings.batch_size, n)
    # A ragged last batch is dropped: BatchNorm statistics of a few views are noisy.
    per_epoch = n // batch
    total = per_epoch * settings.epochs

    state_path = resume_path(target)
    start_epoch = 0
    if state_path.exists():
        state = load_torch_file(state_path, what="segmenter resume file")
        stored = state.get("training") if isinstance(state, dict) else None
        diff = _differences(stored, record)
        if diff or state.get("format") != _RESUME_FORMAT:
            raise ValueError(
                f"segmenter resume file '{state_path}' belongs to a run with other settings "
                f"({'; '.join(diff) or 'another format'}); delete it to start over"
            )
        if int(state.get("views", -1)) != n:
            raise ValueError(
                f"segmenter resume file '{state_path}' was written for {state.get('views')} "
                f"training views, the demo file now gives {n}; delete it to start over"
            )
        if list(state.get("labels", [])) != list(data.labels):
            raise ValueError(
                f"segmenter resume file '{state_path}' has the labels {state.get('labels')}, "
                f"the data {list(data.labels)}; delete it to start over"
            )
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start_epoch = int(state["epoch"])

    bar = progress_bar(
        total, "segmenter training", unit="step", enabled=progress, initial=start_epoch * per_epoch
    )
    try:
        for epoch in range(start_epoch, settings.epochs):
            model.train()
            gen = torch.Generator().manual_seed(settings.seed * 100_003 + epoch)
            order = train_idx[torch.randperm(n, generator=gen)]
            flips = torch.rand(per_epoch, generator=gen) < 0.5
            for b in range(per_epoch):
                step = epoch * per_epoch + b
                for group in optimizer.param_groups:
                    group["lr"] = _learning_rate(settings, step, total)
                part = order[b * batch : (b + 1) * batch]
                x = model.inputs(data.rgb[part], data.depth[part].float())
                y = data.target[part].long()
                if settings.flip and bool(flips[b]):
                    x, y = x.flip(-1), y.flip(-1)
                loss = F.cross_entropy(model(x), y, weight=weight)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                bar.update(1)
                bar.set_postfix_str(f"epoch {epoch + 1}/{settings.epochs} loss {loss.item():.3f}")
            atomic_torch_save(
                {
                    "format": _RESUME_FORMAT,
                    "training": record,
                    "labels": list(data.labels),
                    "epoch": epoch + 1,
                    "views": n,
                    "model": model.state_dict(),
                    "optimizer": optimizer.state_dict(),
                },
                state_path,
            )
    finally:
        bar.close()

    _recalibrate_batch_norm(model, data, train_idx, batch)
    iou = pixel_iou(model, data, val_idx)
    meta = {
        "training": record,
        "data": {
            "data_path": str(data.path),
            "demos": len(data.demos),
            "train_demos": len(train_demos),
            "val_demos": len(val_demos),
            "views": len(data),
            "every": data.every,
            "image_size": list(data.image_size),
            "cameras": data.camera_names,
        },
        "epochs": settings.epochs,
        "steps": total,
        "val_iou": iou,
        "val_miou": float(np.mean(list(iou.values()))) if iou else None,
    }
    model.eval()
    save_segmenter(model, target, meta=meta)
    state_path.unlink(missing_ok=True)
    return target
