"""What the suite runs: its rows (one trained configuration each), its experiments (the
paper's tables, each a list of rows and evaluation settings) and its profiles (sizes).

A row is a stack of ``conf/`` files on top of ``conf/sir.yaml`` and ``conf/suite/base.yaml``
(the paper's setting: static cameras only, one GNN per view, the L1 grounding loss) plus
named overrides; a profile fixes the tasks, demos, epochs, episodes and seeds. Every
deviation from the paper is a row of its own (``sir_bce``, ``sir_proprio``,
``sir_shared``), so its effect is measured. The ablation rows build on SIR (BCE) (``_SIR``
says why).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from sir_pyg.envs.tasks import FAMILIES

__all__ = [
    "DISTRACTOR_RANGE",
    "EXPERIMENTS",
    "PROFILES",
    "ROWS",
    "Experiment",
    "Profile",
    "Row",
    "distractor_count",
    "get_profile",
    "select_experiments",
]

#: The paper's distractor protocol: each evaluation episode "with distractors" gets between
#: 3 and 9 unseen objects (:func:`distractor_count` picks the count from the episode seed).
DISTRACTOR_RANGE: tuple[int, int] = (3, 9)


def distractor_count(seed: int) -> int:
    """Distractor count of evaluation seed ``seed`` in the "with distractors" setting: the
    counts 3..9 in turn, so every row sees the same scenes."""
    low, high = DISTRACTOR_RANGE
    return low + seed % (high - low + 1)


@dataclass(frozen=True)
class Row:
    """One trained configuration.

    Attributes:
        name: the row's id (its cell directories and JSON files are named after it).
        label: the row's name in the tables (the paper's where it has one).
        configs: ``conf/`` files stacked after the suite's base, in order.
        overrides: further ``lightning fit`` arguments (``("--key", "value", ...)``).
        kind: ``"graph"``, ``"image"`` or ``"pointcloud"`` (image and point-cloud rows
            may train fewer epochs, :attr:`Profile.image_epochs` and
            :attr:`Profile.pointcloud_epochs`, and image rows take
            :attr:`Profile.image_overrides`).
        note: what the row changes, for the tables' legend.
        evaluated_from: for a row that trains nothing: the row whose checkpoints it
            evaluates with other scene-graph settings (:data:`PREDICTED_EVALUATION`), in
            that row's cells. (default: ``None``)
        grad_cam: record Grad-CAM maps' relevant-mass share at every plan step of its
            evaluation (image rows; :class:`sir_pyg.policies.agent.PolicyAgent`'s
            ``grad_cam``), for the explanations experiment. (default: ``False``)
    """

    name: str
    label: str
    configs: tuple[str, ...] = ()
    overrides: tuple[str, ...] = ()
    kind: str = "graph"
    note: str = ""
    evaluated_from: str | None = None
    grad_cam: bool = False


_BC = "heads/bc_transformer.yaml"

#: The SIR form the ablation rows build on (node features, views, head, proprioception,
#: shared encoder, predicted graphs): SIR (BCE). The paper's L1 grounding loss (row
#: ``sir_l1``) sits at the floor in the quick profile (4 of 96 episodes, FC-Graph's rate),
#: where an ablation of it would measure nothing; the ``sir_l1`` / ``sir_bce`` pair measures
#: the grounding loss itself.
_SIR = "variants/sir.yaml"

ROWS: dict[str, Row] = {
    r.name: r
    for r in (
        Row("image", "Image", ("baselines/image.yaml",), kind="image", grad_cam=True,
            note="ResNet18 per camera, random initialisation (no ImageNet weights offline)"),
        Row("fc_graph", "FC-Graph", ("variants/fc_graph.yaml",),
            note="fully connected graph, every node kept"),
        Row("sir_l1", "SIR (L1, paper)", ("variants/sir_l1.yaml",),
            note="the paper's L1 grounding loss on the node weights"),
        Row("sir_bce", "SIR (BCE)", (_SIR,),
            note="cross-entropy grounding on the node scores (conf/sir.yaml's form)"),
        Row("random", "Random", ("variants/random.yaml",)),
        Row("naive", "Naive", ("variants/naive.yaml",)),
        Row("threshold", "Threshold", ("variants/threshold.yaml",)),
        Row("topk", "TopK", ("variants/topk.yaml",)),
        Row("label_box", "Graph label+box", (_SIR, "modalities/label_box.yaml"),
            note="SIR (BCE) on label + box nodes"),
        Row("crop", "Graph crop", (_SIR, "modalities/crop.yaml"),
            note="SIR (BCE) on crop nodes"),
        Row("fusion", "Fusion crop+box", (_SIR, "views/fusion.yaml"),
            note="SIR (BCE) on one graph of both views' nodes"),
        Row("points", "Graph points", (_SIR, "modalities/points.yaml"),
            note="SIR (BCE) on point-set nodes"),
        Row("image_film", "Image+FiLM", ("baselines/image_film.yaml",), kind="image"),
        Row("pointcloud", "Point cloud", ("baselines/pointcloud.yaml",), kind="pointcloud"),
        Row("image_pointcloud", "Image+point cloud", ("baselines/image_pointcloud.yaml",),
            kind="image"),
        Row("image_own", "Own pre-trained image", ("baselines/image_own.yaml",), kind="image",
            note="the crop encoder (ResNet8) pre-trained on the suite's frames, fine-tuned on "
                 "whole frames (the paper's own pre-trained image)"),
        Row("bc_image", "Image (BC-T)", ("baselines/image.yaml", _BC), kind="image"),
        Row("bc_topk", "TopK (BC-T)", ("variants/topk.yaml", _BC)),
        Row("bc_sir", "SIR (BC-T)", (_SIR, _BC), note="SIR (BCE) with the BC-Transformer head"),
        Row("sir_proprio", "SIR + proprioception", (_SIR,),
            ("--data.init_args.proprio", "true"),
            note="SIR (BCE) plus the proprioception token (the paper uses static cameras "
                 "only)"),
        Row("sir_predicted", "SIR (predicted graphs)", (_SIR, "graphs/predicted.yaml"),
            note="SIR (BCE) on nodes from the learned RGB-D segmenter in training and "
                 "evaluation"),
        Row("fc_graph_predicted", "FC-Graph (predicted graphs)",
            ("variants/fc_graph.yaml", "graphs/predicted.yaml"),
            note="nodes from the learned RGB-D segmenter in training and evaluation"),
        Row("fc_graph_on_predicted", "FC-Graph, evaluated on predicted graphs",
            evaluated_from="fc_graph",
            note="FC-Graph's checkpoints (ground-truth graphs) run on the segmenter's graphs"),
        Row("sir_l1_on_predicted", "SIR (L1), evaluated on predicted graphs",
            evaluated_from="sir_l1",
            note="SIR (L1)'s checkpoints (ground-truth graphs) run on the segmenter's graphs"),
        Row("sir_shared", "SIR shared encoder", (_SIR,),
            ("--model.init_args.graph.shared", "true"),
            note="SIR (BCE) with one GNN for both views (conf/sir.yaml's setting)"),
    )
}  # fmt: skip

#: The config whose scene-graph settings an ``evaluated_from`` row evaluates with: its
#: ``data.init_args.scene_graph`` keys replace the checkpoint's
#: (:func:`sir_pyg.pipeline.evaluate.evaluate_checkpoint`'s ``scene_graph``).
PREDICTED_EVALUATION = "graphs/predicted.yaml"


@dataclass(frozen=True)
class Experiment:
    """One of the paper's tables.

    Attributes:
        name: its id (``--only``).
        title: the table's title.
        rows: its rows, in table order.
        distractors: also evaluate its rows with 3-9 distractors (:data:`DISTRACTOR_RANGE`).
        needs: other experiments whose cells it reads (explanations read the rollouts).
    """

    name: str
    title: str
    rows: tuple[str, ...]
    distractors: bool = False
    needs: tuple[str, ...] = ()


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment("main", "Main results (MDT-style diffusion head)",
                   ("image", "fc_graph", "sir_l1", "sir_bce")),
        Experiment("sparsification", "Sparsification ablations",
                   ("random", "naive", "threshold", "topk", "sir_l1", "sir_bce")),
        Experiment("features", "Node features and baselines",
                   ("label_box", "crop", "sir_bce", "fusion", "points", "image_film",
                    "pointcloud", "image_pointcloud", "image_own")),
        Experiment("distractors", "Unseen distractor objects (0 vs 3-9)",
                   ("image", "fc_graph", "threshold", "topk", "sir_l1", "sir_bce"),
                   distractors=True),
        Experiment("bc_transformer", "BC-Transformer head", ("bc_image", "bc_topk", "bc_sir")),
        Experiment("fidelity", "Deviations from the paper's setting",
                   ("sir_l1", "sir_proprio", "sir_shared", "sir_bce")),
        Experiment("predicted", "Generated graphs (learned segmenter instead of the "
                   "simulator's masks)", ("fc_graph", "sir_l1", "sir_bce",
                                          "fc_graph_on_predicted", "sir_l1_on_predicted",
                                          "fc_graph_predicted", "sir_predicted")),
        Experiment("explanations", "Explanations of the kept sub-graph",
                   ("sir_l1", "sir_bce", "topk", "threshold"), distractors=True,
                   needs=("distractors",)),
    )
}  # fmt: skip


@dataclass(frozen=True)
class Profile:
    """The sizes of one run of the suite.

    Attributes:
        name: ``smoke``, ``quick`` or ``paper``.
        tasks: the instructions (task ids); one multi-task policy per row is trained on all.
        demos_per_task: scripted-expert demos per task.
        epochs: training epochs of graph rows.
        image_epochs: training epochs of image rows (the dense baselines, whose training
            samples cost more than a graph row's).
        episodes: evaluation episodes per (task, training seed, distractor setting).
        seeds: training seeds (the paper's protocol: two).
        experiments: the experiments ``run`` runs by default.
        rows: experiment → rows run in this profile, where a profile runs fewer than the
            experiment has.
        overrides: ``lightning fit`` arguments of every cell (batch size, pre-training).
        image_overrides: further ``lightning fit`` arguments of image rows (a lower
            resolution). (default: none)
        eval_workers: rollout processes per cell.
        cell_timeout: seconds a cell's training may take before it is recorded as failed.
        pointcloud_epochs: training epochs of point-cloud rows. (default: ``None``,
            :attr:`image_epochs`)
        horizons: evaluation control steps per episode by family or task id, over the
            environments' defaults (lift 200, stack 300, place 300, topple 150). (default:
            the defaults)
        description: how the sizes were chosen.
    """

    name: str
    tasks: tuple[str, ...]
    demos_per_task: int
    epochs: int
    image_epochs: int
    episodes: int
    seeds: tuple[int, ...]
    experiments: tuple[str, ...]
    rows: dict[str, tuple[str, ...]] = field(default_factory=dict)
    overrides: tuple[str, ...] = ()
    image_overrides: tuple[str, ...] = ()
    eval_workers: int = 2
    cell_timeout: float = 2700.0
    pointcloud_epochs: int | None = None
    horizons: dict[str, int] = field(default_factory=dict)
    description: str = ""

    def row_epochs(self, kind: str) -> int:
        """Training epochs of a row of ``kind`` (:attr:`Row.kind`)."""
        if kind == "image":
            return self.image_epochs
        if kind == "pointcloud":
            return self.image_epochs if self.pointcloud_epochs is None else self.pointcloud_epochs
        return self.epochs

    def __post_init__(self) -> None:
        unknown = sorted(set(self.experiments) - set(EXPERIMENTS))
        if unknown:
            raise ValueError(f"profile {self.name!r}: unknown experiments {unknown}")
        for exp, rows in self.rows.items():
            if exp not in EXPERIMENTS:
                raise ValueError(f"profile {self.name!r}: rows for unknown experiment {exp!r}")
            extra = sorted(set(rows) - set(EXPERIMENTS[exp].rows))
            if extra:
                raise ValueError(
                    f"profile {self.name!r}: rows {extra} are not in experiment {exp!r} "
                    f"(its rows: {list(EXPERIMENTS[exp].rows)})"
                )
        if not self.tasks or not self.seeds:
            raise ValueError(f"profile {self.name!r} needs tasks and seeds")
        keys = ["demos_per_task", "epochs", "image_epochs", "episodes", "eval_workers"]
        for key in keys + (["pointcloud_epochs"] if self.pointcloud_epochs is not None else []):
            value = getattr(self, key)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"profile {self.name!r}: {key} must be >= 1, got {value!r}")
        for key, value in self.horizons.items():
            if key not in FAMILIES and key not in self.tasks:
                raise ValueError(
                    f"profile {self.name!r}: horizons key {key!r} is neither a family "
                    f"{sorted(FAMILIES)} nor one of its tasks"
                )
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(
                    f"profile {self.name!r}: horizons[{key!r}] must be an int >= 1, got {value!r}"
                )

    def experiment_rows(self, experiment: str) -> tuple[str, ...]:
        """The rows of ``experiment`` in this profile."""
        return self.rows.get(experiment, EXPERIMENTS[experiment].rows)


#: 12 instructions over the four families (3 lift, 3 stack, 4 place, 2 topple).
QUICK_TASKS: tuple[str, ...] = (
    "lift_red_cube",
    "lift_blue_cylinder",
    "lift_orange_ball",
    "stack_red_cube_green_cube",
    "stack_green_cube_blue_cylinder",
    "stack_red_cube_yellow_cylinder",
    "place_red_cube_purple_mark",
    "place_green_cube_navy_mark",
    "place_blue_cylinder_purple_mark",
    "place_yellow_cylinder_navy_mark",
    "topple_blue_cylinder",
    "topple_yellow_cylinder",
)

_ALL = tuple(EXPERIMENTS)

PROFILES: dict[str, Profile] = {
    p.name: p
    for p in (
        Profile(
            "smoke",
            tasks=("lift_red_cube", "stack_red_cube_green_cube", "place_red_cube_purple_mark",
                   "topple_blue_cylinder"),
            demos_per_task=1, epochs=1, image_epochs=1, episodes=1, seeds=(0,),
            experiments=_ALL,
            overrides=("--data.init_args.batch_size", "8", "--pretrain.max_epochs", "1",
                       "--data.init_args.text_encoder", "hashing"),
            eval_workers=1, cell_timeout=900.0,
            description="every experiment's code path on tiny data",
        ),
        Profile(
            "quick",
            tasks=QUICK_TASKS, demos_per_task=20, epochs=16, image_epochs=10, episodes=8,
            pointcloud_epochs=3,
            seeds=(0, 1), experiments=_ALL,
            rows={"features": ("label_box", "sir_bce", "fusion", "points", "pointcloud")},
            overrides=("--data.init_args.stride", "2"),
            image_overrides=("--model.init_args.image.resize", "64"),
            horizons={"lift": 120, "stack": 220, "place": 220, "topple": 100},
            description=(
                "the 2-core CPU profile: 20 demos per task with every second frame as a "
                "training window (neighbouring frames are near-duplicates), 16 epochs "
                "(~1,950 steps of 64: what a 45-minute cell leaves for training beside its "
                "evaluation; 8 epochs left SIR (BCE) at 1 of 61 episodes); image rows at 64 x "
                "64 (ResNet18 steps cost ~40x a graph row's at 128 x 128) and 10 epochs "
                "(~2,480 steps of 32, ~30 min: 63 % of SIR's training samples; 3 epochs, 19 "
                "%, left Image at 2 of 96 episodes); point-cloud rows 3 epochs (their steps "
                "cost ~6x a graph row's); "
                "evaluation horizons about twice the expert's mean episode (lift 46, stack "
                "85, place 96, topple 39 steps) and above its longest; the ablation rows "
                "(node features, Fusion, BC-T, proprioception, shared encoder, predicted "
                "graphs) build on SIR (BCE): SIR (L1, paper) succeeded in 4 of 96 episodes "
                "at this budget, FC-Graph's floor, where an ablation of it measures nothing"
            ),
        ),
        Profile(
            "paper",
            tasks=QUICK_TASKS, demos_per_task=50, epochs=100, image_epochs=100, episodes=100,
            seeds=(0, 1), experiments=_ALL,
            overrides=("--model.init_args.diffusion.width", "512",
                       "--model.init_args.diffusion.encoder_layers", "4",
                       "--model.init_args.diffusion.decoder_layers", "4",
                       "--model.init_args.diffusion.heads", "8"),
            cell_timeout=86400.0,
            description="the paper's sizes, for GPU machines",
        ),
    )
}  # fmt: skip


def get_profile(name: str) -> Profile:
    """The profile ``name``.

    Raises:
        ValueError: no such profile (the message lists them).
    """
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; profiles: {sorted(PROFILES)}")
    return PROFILES[name]


def select_experiments(profile: Profile, only: Sequence[str] | None = None) -> list[str]:
    """The experiments to run: ``only`` (checked) or the profile's, with what they need.

    Raises:
        ValueError: ``only`` names an experiment that does not exist.
    """
    if only is None:
        chosen = list(profile.experiments)
    else:
        unknown = [e for e in only if e not in EXPERIMENTS]
        if unknown:
            raise ValueError(f"unknown experiments {unknown}; experiments: {list(EXPERIMENTS)}")
        chosen = list(dict.fromkeys(only))
    for name in list(chosen):
        for need in EXPERIMENTS[name].needs:
            if need not in chosen:
                chosen.append(need)
    return chosen
