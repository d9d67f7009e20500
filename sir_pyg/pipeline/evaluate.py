"""Stage 5 of the main job: closed-loop rollouts of a trained checkpoint in the embedded
suite (:func:`sir_pyg.eval.runner.run`), one JSONL record per episode.

During ``lightning fit`` the same runner is called by the
:class:`~sir_pyg.training.rollout_callback.RolloutEvaluation` callback (the main job's final
evaluation, trained vs untrained); this stage evaluates a checkpoint on its own, e.g. on
other tasks, seeds or distractor counts.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.envs.protocol import EnvFactory
from sir_pyg.eval.runner import RolloutResults, run
from sir_pyg.training.module import AgentFactory, model_name


def checkpoint_agent_factory(
    checkpoint: str | Path,
    seed: int = 0,
    compile: bool = False,
    trust_checkpoint: bool = False,
    grad_cam: bool = False,
) -> AgentFactory:
    """The picklable agent factory of a :class:`~sir_pyg.training.module.PolicyModule`
    checkpoint (read with ``weights_only=True`` unless ``trust_checkpoint``); ``compile``
    and ``grad_cam`` are :class:`~sir_pyg.policies.agent.PolicyAgent`'s.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a PolicyModule checkpoint.
    """
    return AgentFactory.from_checkpoint(
        checkpoint, trust_checkpoint, seed=seed, compile=compile, grad_cam=grad_cam
    )


#: Scene-graph settings an evaluation may replace: they change how nodes are found or the
#: arithmetic the frozen encoders run in, not the sizes of what the policy reads.
EVALUATION_SCENE_GRAPH_KEYS = (
    "segmenter",
    "min_confidence",
    "min_pixels",
    "opening",
    "encoder_precision",
)


def override_scene_graph(settings: Mapping[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    """The checkpoint's scene-graph ``settings`` (a plain dict) with ``changes`` applied,
    checked by building the :class:`~sir_pyg.data.scene_graph_config.SceneGraphConfig`.

    Raises:
        ValueError: a key of ``changes`` outside :data:`EVALUATION_SCENE_GRAPH_KEYS` (naming
            it), or an invalid value (the config's own error).
    """
    bad = sorted(set(changes) - set(EVALUATION_SCENE_GRAPH_KEYS))
    if bad:
        raise ValueError(
            f"scene_graph overrides {bad} cannot change at evaluation (the policy was trained "
            f"on them); allowed: {list(EVALUATION_SCENE_GRAPH_KEYS)}"
        )
    merged = {**dict(settings), **dict(changes)}
    SceneGraphConfig.from_dict(merged)  # validates
    return merged


def evaluate_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    tasks: Sequence[str] = ("lift",),
    episodes: int = 4,
    seeds: Sequence[int] | None = None,
    distractors: int | Sequence[int] = 0,
    workers: int = 1,
    model: str = "",
    train_seed: int | None = None,
    save_frames: bool = False,
    compile: bool = False,
    progress: bool = True,
    env_factory: EnvFactory | None = None,
    scene_graph: Mapping[str, Any] | None = None,
    grad_cam: bool = False,
    horizons: Mapping[str, int] | None = None,
) -> RolloutResults:
    """Roll out ``checkpoint`` on ``episodes`` seeded episodes of each task and distractor
    count, appending the records to ``out``.

    Resumable and idempotent: episodes already in ``out`` are skipped, so a killed
    evaluation continues where it stopped and a finished one does nothing.

    Args:
        checkpoint: a Lightning checkpoint of ``PolicyModule``.
        out: the JSONL results file.
        tasks: task ids, family names or ``"all"``. (default: ``("lift",)``)
        episodes: episodes per task and distractor count. (default: ``4``)
        seeds: evaluation seeds. (default: ``range(episodes)``)
        distractors: distractor count or counts. (default: ``0``)
        workers: rollout processes. (default: ``1``)
        model: model name in the records. (default: the checkpoint's ``model_name``)
        train_seed: training seed recorded with each episode. (default: ``None``)
        save_frames: keep the first camera's RGB of each plan. (default: ``False``)
        compile: compile the policy's inference paths. (default: ``False``)
        progress: progress bar. (default: ``True``)
        env_factory: the environments. (default: ``None``, the embedded tabletop suite)
        scene_graph: settings of the checkpoint's scene-graph transform to replace for this
            evaluation (:class:`~sir_pyg.data.scene_graph_config.SceneGraphConfig` fields),
            e.g. ``{"segmenter": "data/encoders/segmenter.pt"}``: a policy trained on
            ground-truth graphs evaluated on predicted ones. Settings that change the
            policy's input sizes (modalities, views, crop encoder) are refused. (default:
            ``None``)
        grad_cam: record each plan's per-camera Grad-CAM share on the relevant objects
            (image policies only, needs captum: :class:`~sir_pyg.policies.agent.PolicyAgent`).
            (default: ``False``)
        horizons: control steps per episode by task id or family, over the environments'
            defaults (:func:`sir_pyg.eval.runner.resolve_horizons`). (default: ``None``)

    Raises:
        ValueError: ``scene_graph`` names an unknown or an input-changing setting;
            ``grad_cam`` for a policy without an image encoder; a ``horizons`` key that is
            neither a task id nor a family, or a horizon < 1.
    """
    factory = checkpoint_agent_factory(checkpoint, compile=compile, grad_cam=grad_cam)
    name = model or model_name(factory.hparams)
    if scene_graph:
        factory.hparams = {
            **factory.hparams,
            "scene_graph": override_scene_graph(factory.hparams["scene_graph"], scene_graph),
        }
    sg = factory.hparams.get("scene_graph") or {}
    cameras = sg.get("cameras") if isinstance(sg, dict) else None
    return run(
        factory,
        list(tasks),
        episodes,
        seeds=seeds,
        distractors=distractors,
        workers=workers,
        out=Path(out),
        cameras=list(cameras) if cameras else None,  # None: the environment's own
        progress=progress,
        model=name,
        train_seed=train_seed,
        save_frames=save_frames,
        env_factory=env_factory,
        horizons=horizons,
    )
