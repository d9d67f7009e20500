"""Closed-loop rollout evaluation during ``lightning fit`` and in ``lightning test``.

:class:`RolloutEvaluation` runs :func:`sir_pyg.eval.runner.run` with the module's current
weights (``pl_module.agent_factory()``) at the end of every ``every_n_epochs``-th validation
epoch and at the end of testing, writes the records to ``<out_dir>/epoch_<NNNN>.jsonl`` or
``<out_dir>/test.jsonl`` and logs ``rollout/success``, ``rollout/success/<task>`` and, with
several distractor counts, ``rollout/success/distractors_<n>``. On the other validation
epochs it logs the last values (``0.0`` before the first evaluation), so a
``ModelCheckpoint(monitor="rollout/success")`` always finds its metric. After each
evaluation rank 0 prints the success per task, per distractor count and overall in percent
with its 95 % Wilson interval and the number of episodes (:meth:`RolloutEvaluation.summary`),
beside the untrained baseline's when there is one; that baseline's records carry the model
name ``<model>_untrained`` (:data:`~sir_pyg.constants.UNTRAINED_SUFFIX`), so one report
can hold both.

Under DDP (``trainer.world_size > 1``) rank ``r`` runs the seeds ``seeds[r::world_size]``
of every task (resumable shard ``<file>.rank<r>``), the records are gathered with
``torch.distributed.all_gather_object`` and rank 0 writes the JSONL file; every rank logs
the same gathered values.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.utilities import rank_zero_info

from sir_pyg.constants import (
    METRIC_ROLLOUT_SUCCESS,
    REC_DISTRACTORS,
    REC_EPISODE_ID,
    REC_SUCCESS,
    REC_TASK,
    UNTRAINED_SUFFIX,
)
from sir_pyg.envs.make_env import DEFAULT_CAMERAS, TabletopEnvFactory
from sir_pyg.envs.robocasa import RoboCasaEnvFactory
from sir_pyg.eval.runner import (
    RolloutResults,
    episode_id,
    resolve_distractors,
    resolve_horizons,
    resolve_seeds,
    resolve_tasks,
    run,
    write_jsonl,
)
from sir_pyg.statistics import Interval, wilson_interval


def gather_objects(trainer: pl.Trainer, obj: Any) -> list[Any]:
    """``obj`` of every rank, in rank order (``[obj]`` without distributed training)."""
    if trainer.world_size <= 1:
        return [obj]
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        raise RuntimeError(
            f"trainer.world_size={trainer.world_size} but torch.distributed is not initialised:"
            " cannot gather the rollout records of the other ranks"
        )
    out: list[Any] = [None] * trainer.world_size
    dist.all_gather_object(out, obj)
    return out


UNTRAINED_FILE = "untrained.jsonl"


class RolloutEvaluation(pl.Callback):
    """Evaluate the policy by rollouts every ``every_n_epochs`` epochs and in testing.

    Args:
        tasks: task ids, family names (``"lift"``) or ``"all"``.
        episodes: episodes per task and distractor count. (default: ``10``)
        every_n_epochs: evaluate after validation epochs ``n-1, 2n-1, ...``. (default: ``1``)
        distractors: distractor count or counts. (default: ``0``)
        workers: rollout worker processes per rank; ``1`` runs in the trainer's process.
            (default: ``1``)
        out_dir: folder of the result files. (default: ``"rollouts"``)
        seeds: evaluation seeds (``episodes`` of them, < 1_000_000).
            (default: ``range(episodes)``)
        image_size: square image side of the observations. (default: ``128``)
        cameras: cameras of the observations. (default: the two fixed views)
        horizons: control steps by task id or family (over the runner's defaults).
        model: model name in the records. (default: the module's class name)
        train_seed: training seed recorded. (default: ``None``)
        save_frames: save a PNG of the first camera at every plan. (default: ``False``)
        progress: show the runner's progress bar on rank 0. (default: ``True``)
        on_test: also evaluate in ``on_test_epoch_end``. (default: ``True``)
        compare_untrained: at the first evaluation, also run the same episodes with the
            module's untrained initialisation (``untrained_agent_factory()``), written to
            ``untrained.jsonl`` with the model name ``<model>_untrained`` and logged as
            ``rollout/success_untrained``. (default: ``False``)
        env_factory: the environments (:class:`~sir_pyg.envs.protocol.EnvFactory`):
            ``sir_pyg.envs.robocasa.RoboCasaEnvFactory`` for RoboCasa kitchens; tasks,
            horizons and distractor counts are checked against it. Configs name one of the
            package's two factories (the hint lists them, so LightningCLI can build them
            from ``class_path``); from Python any ``EnvFactory`` works.
            (default: ``None``, the embedded tabletop suite)
    """

    def __init__(
        self,
        tasks: str | Sequence[str],
        episodes: int = 10,
        every_n_epochs: int = 1,
        distractors: int | Sequence[int] = 0,
        workers: int = 1,
        out_dir: str | os.PathLike[str] = "rollouts",
        seeds: Sequence[int] | None = None,
        image_size: int = 128,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        horizons: Mapping[str, int] | None = None,
        model: str | None = None,
        train_seed: int | None = None,
        save_frames: bool = False,
        progress: bool = True,
        on_test: bool = True,
        compare_untrained: bool = False,
        env_factory: TabletopEnvFactory | RoboCasaEnvFactory | None = None,
    ) -> None:
        super().__init__()
        if isinstance(every_n_epochs, bool) or not isinstance(every_n_epochs, int):
            raise ValueError(f"every_n_epochs must be an integer >= 1, got {every_n_epochs!r}")
        if every_n_epochs < 1:
            raise ValueError(f"every_n_epochs must be an integer >= 1, got {every_n_epochs!r}")
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        self.env_factory = env_factory
        self.tasks = (
            env_factory.resolve_tasks(tasks, what="tasks") if env_factory else resolve_tasks(tasks)
        )
        self.seeds = resolve_seeds(episodes, seeds)
        self.distractors = resolve_distractors(distractors, env_factory)
        self.horizons = resolve_horizons(self.tasks, horizons, env_factory)
        self.episodes = int(episodes)
        self.every_n_epochs = every_n_epochs
        self.workers = workers
        self.out_dir = Path(out_dir)
        self.image_size = int(image_size)
        self.cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        self.model = model
        self.train_seed = train_seed
        self.save_frames = bool(save_frames)
        self.progress = bool(progress)
        self.on_test = bool(on_test)
        self.compare_untrained = bool(compare_untrained)
        self.untrained: dict[str, float] | None = None
        self.untrained_results: RolloutResults | None = None
        self.last: dict[str, float] = self._placeholder()
        self.last_results: RolloutResults | None = None

    # -- metrics -----------------------------------------------------------------------------
    def _metric_names(self) -> list[str]:
        names = [METRIC_ROLLOUT_SUCCESS, *(f"{METRIC_ROLLOUT_SUCCESS}/{t}" for t in self.tasks)]
        if len(self.distractors) > 1:
            names += [f"{METRIC_ROLLOUT_SUCCESS}/distractors_{d}" for d in self.distractors]
        return names

    def _placeholder(self) -> dict[str, float]:
        return dict.fromkeys(self._metric_names(), 0.0)

    def metrics(self, results: RolloutResults) -> dict[str, float]:
        """Success rates of ``results`` under the logged names."""
        out = {METRIC_ROLLOUT_SUCCESS: results.success_rate()}
        for t in self.tasks:
            out[f"{METRIC_ROLLOUT_SUCCESS}/{t}"] = results.success_rate(task=t)
        if len(self.distractors) > 1:
            for d in self.distractors:
                out[f"{METRIC_ROLLOUT_SUCCESS}/distractors_{d}"] = results.success_rate(
                    distractors=d
                )
        return out

    def intervals(self, results: RolloutResults, level: float = 0.95) -> dict[str, Interval]:
        """Wilson intervals of the success of ``results`` under the logged names (``n``: the
        episodes; NaN estimate and [0, 1] where none match)."""
        counts = dict.fromkeys(self._metric_names(), (0, 0))

        def add(name: str, ok: bool) -> None:
            k, n = counts[name]
            counts[name] = (k + ok, n + 1)

        for r in results:
            ok = bool(r[REC_SUCCESS])
            add(METRIC_ROLLOUT_SUCCESS, ok)
            if f"{METRIC_ROLLOUT_SUCCESS}/{r[REC_TASK]}" in counts:
                add(f"{METRIC_ROLLOUT_SUCCESS}/{r[REC_TASK]}", ok)
            if f"{METRIC_ROLLOUT_SUCCESS}/distractors_{r[REC_DISTRACTORS]}" in counts:
                add(f"{METRIC_ROLLOUT_SUCCESS}/distractors_{r[REC_DISTRACTORS]}", ok)
        return {name: wilson_interval(k, n, level) for name, (k, n) in counts.items()}

    def _log(self, pl_module: pl.LightningModule, values: Mapping[str, float]) -> None:
        for name, value in values.items():
            pl_module.log(name, float(value), sync_dist=True)
        if self.untrained is not None:
            pl_module.log(
                f"{METRIC_ROLLOUT_SUCCESS}_untrained",
                float(self.untrained[METRIC_ROLLOUT_SUCCESS]),
                sync_dist=True,
            )

    # -- hooks -------------------------------------------------------------------------------
    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        epoch = trainer.current_epoch
        if (epoch + 1) % self.every_n_epochs == 0:
            self.evaluate(trainer, pl_module, self.out_dir / f"epoch_{epoch:04d}.jsonl")
        self._log(pl_module, self.last)

    def on_test_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not self.on_test:
            return
        self.evaluate(trainer, pl_module, self.out_dir / "test.jsonl")
        self._log(pl_module, self.last)

    # -- evaluation --------------------------------------------------------------------------
    def evaluate(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, out: Path
    ) -> RolloutResults:
        """Run this rank's share of the episodes, gather all ranks', write ``out`` (rank 0).

        Sets :attr:`last` (the metrics) and :attr:`last_results` (every rank's records);
        with ``compare_untrained``, at the first evaluation :attr:`untrained` and
        :attr:`untrained_results` likewise (after a resume, rank 0 reads the latter back
        from ``untrained.jsonl``).

        Raises:
            AttributeError: the module has no ``agent_factory()``.
        """
        make = getattr(pl_module, "agent_factory", None)
        if not callable(make):
            raise AttributeError(
                f"{type(pl_module).__name__} has no agent_factory(): RolloutEvaluation needs "
                "a LightningModule providing a picklable Callable[[], RolloutAgent]"
            )
        self.last_results = self._rollouts(trainer, pl_module, make(), out)
        self.last = self.metrics(self.last_results)
        base_file = out.with_name(UNTRAINED_FILE)
        if self.compare_untrained and self.untrained is None:
            untrained = getattr(pl_module, "untrained_agent_factory", None)
            if callable(untrained):
                self.untrained_results = self._rollouts(
                    trainer, pl_module, untrained(), base_file, untrained=True
                )
                self.untrained = self.metrics(self.untrained_results)
        elif (
            self.untrained is not None
            and self.untrained_results is None
            and trainer.global_rank == 0
            and base_file.is_file()
        ):
            # resumed: the metrics came from the state dict, the records are in the file
            try:
                self.untrained_results = RolloutResults.load(base_file)
            except (OSError, ValueError):
                self.untrained_results = None  # the summary then shows the rates only
        if trainer.global_rank == 0:
            rank_zero_info(self.summary())
        return self.last_results

    def _rollouts(
        self,
        trainer: pl.Trainer,
        pl_module: pl.LightningModule,
        factory: Any,
        out: Path,
        untrained: bool = False,
    ) -> RolloutResults:
        """This rank's share of the episodes with ``factory``'s agent, gathered over the
        ranks in a fixed order; rank 0 writes ``out`` when there are several ranks.
        ``untrained`` names the records' model ``<model>_untrained``."""
        world, rank = max(1, int(trainer.world_size)), int(trainer.global_rank)
        mine = self.seeds[rank::world]
        model = self.model or str(getattr(pl_module, "model_name", type(pl_module).__name__))
        if untrained:
            model += UNTRAINED_SUFFIX
        records: list[dict[str, Any]] = []
        if mine:
            shard = out if world == 1 else out.with_name(f"{out.name}.rank{rank}")
            results = run(
                factory,
                self.tasks,
                len(mine),
                seeds=mine,
                distractors=self.distractors,
                workers=self.workers,
                out=shard,
                cameras=self.cameras,
                image_size=self.image_size,
                horizons=self.horizons,
                progress=self.progress and rank == 0,
                model=model,
                train_seed=self.train_seed,
                save_frames=self.save_frames,
                env_factory=self.env_factory,
            )
            records = results.records
        gathered = [r for part in gather_objects(trainer, records) for r in part]
        order = {
            episode_id(model, self.train_seed, t, s, d): i
            for i, (t, d, s) in enumerate(
                (t, d, s) for t in self.tasks for d in self.distractors for s in self.seeds
            )
        }
        gathered.sort(key=lambda r: order.get(r[REC_EPISODE_ID], len(order)))
        if world > 1 and rank == 0:
            write_jsonl(out, gathered)
        return RolloutResults(gathered, out)

    def summary(self) -> str:
        """Success of the last evaluation (and of the untrained policy) per task, per
        distractor count (with several) and overall (``all``): percent, the 95 % Wilson
        interval and the number of episodes; the rate only where the records are not at
        hand (the untrained metrics of a resumed run whose file is gone)."""

        def column(
            values: Mapping[str, float] | None, results: RolloutResults | None
        ) -> dict[str, str]:
            if results is not None:
                return {k: iv.format() for k, iv in self.intervals(results).items()}
            return {k: f"{100 * v:.1f}" for k, v in (values or {}).items()}

        trained = column(self.last, self.last_results)
        base = column(self.untrained, self.untrained_results) if self.untrained else None
        head = "| task | success |" + (" untrained |" if base is not None else "")
        lines = [head, "|---|---|" + ("---|" if base is not None else "")]
        for name in self.last:
            task = name[len(METRIC_ROLLOUT_SUCCESS) + 1 :] or "all"
            row = f"| {task} | {trained.get(name, '–')} |"
            if base is not None:
                row += f" {base.get(name, '–')} |"
            lines.append(row)
        return "rollout success, % [95 % Wilson interval] (n = episodes):\n" + "\n".join(lines)

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {"last": dict(self.last)}
        if self.untrained is not None:
            state["untrained"] = dict(self.untrained)
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.last = {**self._placeholder(), **state_dict.get("last", {})}
        if "untrained" in state_dict:
            self.untrained = dict(state_dict["untrained"])

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(tasks={self.tasks}, episodes={self.episodes}, "
            f"every_n_epochs={self.every_n_epochs}, distractors={self.distractors}, "
            f"workers={self.workers}, out_dir={str(self.out_dir)!r})"
        )
