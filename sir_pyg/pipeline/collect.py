"""Stage 1 of the main job: the demo file, collected with the embedded suite's scripted
experts (:func:`sir_pyg.envs.collect.collect`, in a process of its own)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from sir_pyg.envs import CAMERAS
from sir_pyg.envs.collect import check_collection_settings, collect_in_subprocess, existing_slots
from sir_pyg.envs.tasks import resolve_tasks

#: The config key of the settings (``collect:`` beside ``data:`` in ``conf/sir.yaml``).
KEY = "collect"


def _count(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{KEY}.{name} must be an int >= {minimum}, got {value!r}")


@dataclass(frozen=True)
class DemoCollection:
    """Settings of the collection stage: which demos the demo file must hold.

    Checked when built (the CLI builds them while parsing, before any data work).

    Args:
        tasks: task ids or family names (``"lift"``) or ``"all"``. (default: ``("lift",)``)
        demos_per_task: successful demos per task. (default: ``20``)
        workers: rendering processes. (default: ``2``)
        seed: base collection seed. (default: ``0``)
        noise: std of the noise added to the executed arm actions; the stored labels are
            the expert's clean actions (DART-style recovery data). (default: ``0.0``)
        image_size: square image side. (default: ``128``)
        max_steps: control steps per attempt. (default: ``200``)
        allow_partial: go on with the demos collected when some slots stay empty after
            every attempt (said in one warning); otherwise that is an error naming the file
            and the count. A crashed collection is always an error. (default: ``False``)
    """

    tasks: tuple[str, ...] = ("lift",)
    demos_per_task: int = 20
    workers: int = 2
    seed: int = 0
    noise: float = 0.0
    image_size: int = 128
    max_steps: int = 200
    allow_partial: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            raise ValueError(f"{KEY}.tasks must be a list of names, got {self.tasks!r}")
        object.__setattr__(self, "tasks", tuple(self.tasks))
        resolve_tasks(self.tasks, what=f"{KEY}.tasks")
        for name in ("demos_per_task", "workers", "image_size", "max_steps"):
            _count(name, getattr(self, name), 1)
        _count("seed", self.seed, 0)
        if isinstance(self.noise, bool) or not isinstance(self.noise, (int, float)):
            raise ValueError(f"{KEY}.noise must be a number, got {self.noise!r}")
        if not 0.0 <= float(self.noise) < float("inf"):
            raise ValueError(f"{KEY}.noise must be >= 0 and finite, got {self.noise!r}")

    @property
    def task_ids(self) -> list[str]:
        """The task ids the settings name, families expanded."""
        return resolve_tasks(self.tasks, what=f"{KEY}.tasks")

    def wanted_slots(self) -> set[tuple[str, int]]:
        """Every ``(task, slot)`` the finished file holds."""
        return {(t, i) for t in self.task_ids for i in range(self.demos_per_task)}


@dataclass(frozen=True)
class CollectionOutcome:
    """What :func:`collect_demos` found and did.

    Args:
        path: the demo file.
        wanted: demo slots the settings ask for.
        missing_before: slots missing when the stage started (``0``: nothing was run and
            the file was not opened for writing).
        missing_after: slots still empty when it ended (``> 0`` only with
            ``allow_partial``).
    """

    path: Path
    wanted: int
    missing_before: int
    missing_after: int

    @property
    def ran(self) -> bool:
        return self.missing_before > 0


def check_cameras(cameras: Sequence[str]) -> None:
    """The collector renders the embedded suite's cameras only."""
    if not cameras or any(cam not in CAMERAS for cam in cameras):
        raise ValueError(
            f"data.scene_graph.cameras must be among {CAMERAS} to collect demos, "
            f"got {list(cameras)!r}"
        )


def collect_demos(
    data_path: str | Path,
    settings: DemoCollection,
    cameras: Sequence[str],
    progress: bool = True,
) -> CollectionOutcome:
    """Fill the missing demo slots of ``data_path`` (creating the file if needed).

    Idempotent: a file that already holds every wanted slot is not opened for writing (its
    modification time keys the scene-graph cache). Resumable: the collector keeps every
    demo it finished, and a re-run collects only the slots still missing. A file collected
    with other ``noise``/``seed`` settings is refused, naming both.

    Args:
        data_path: the demo file.
        settings: which demos, how.
        cameras: the cameras rendered into each demo.
        progress: the collector's progress bar. (default: ``True``)

    Raises:
        ValueError: the file was collected with other settings, or a camera is not one
            of the suite's.
        RuntimeError: the collection failed, or slots stayed empty without
            ``allow_partial``.
    """
    path = Path(data_path)
    check_cameras(cameras)
    check_collection_settings(path, settings.noise, settings.seed)
    wanted = settings.wanted_slots()
    missing = len(wanted - existing_slots(path))
    if not missing:
        return CollectionOutcome(path, len(wanted), 0, 0)
    complete = collect_in_subprocess(
        path,
        settings.task_ids,
        settings.demos_per_task,
        seed=settings.seed,
        workers=settings.workers,
        cameras=list(cameras),
        image_size=settings.image_size,
        noise=settings.noise,
        max_steps=settings.max_steps,
        progress=progress,
    )
    empty = 0 if complete else len(wanted - existing_slots(path))
    if empty and not settings.allow_partial:
        raise RuntimeError(
            f"{path}: {empty} of {len(wanted)} demo slots stayed empty after every attempt "
            f"(see the collection report above); set {KEY}.allow_partial=true to go on "
            "with the demos collected"
        )
    if empty:
        warnings.warn(
            f"{path}: {empty} of {len(wanted)} demo slots stayed empty; going on with the "
            f"demos collected ({KEY}.allow_partial)",
            stacklevel=2,
        )
    return CollectionOutcome(path, len(wanted), missing, empty)
