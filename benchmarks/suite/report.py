"""The suite's tables, comparisons and figures, from the per-cell JSON on disk.

Success cells are pooled over training seeds: rate, episodes and the Wilson 95 % interval
of the pooled counts (:func:`sir_pyg.statistics.pooled_wilson`), with each seed's rate
beside. A comparison of two rows is a paired difference over the episodes both ran (same
task, evaluation seed, distractor setting and training-seed index), with a bootstrap
interval that resamples training seeds, then episodes
(:func:`sir_pyg.statistics.paired_difference`); "not distinguishable at this N" where the
interval holds 0. The drop under distractors pairs each model's episode with and without
distractors on the same task and seed.
"""

from __future__ import annotations

import json
import re
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from benchmarks.suite.cells import REPO, read_json
from benchmarks.suite.profiles import EXPERIMENTS, ROWS, Profile
from sir_pyg.statistics import Interval, PairedDifference, paired_difference, pooled_wilson

__all__ = [
    "COMPARISONS",
    "READINGS",
    "Reading",
    "SuiteResults",
    "explanations_html",
    "load_readings",
    "load_results",
    "page_cells",
    "write_report",
]

#: The hand-written readings of a results folder's tables (:func:`load_readings`).
READINGS = "readings.md"

#: The SIR rows whose kept sub-graph the image rows' Grad-CAM maps are set beside.
SIR_ROWS: tuple[str, ...] = ("sir_l1", "sir_bce")

#: The paper's comparisons, per experiment: (a, b) is reported as rate(a) − rate(b).
COMPARISONS: dict[str, tuple[tuple[str, str], ...]] = {
    "main": (("sir_l1", "fc_graph"), ("sir_l1", "image"), ("sir_bce", "fc_graph"),
             ("sir_bce", "image"), ("sir_bce", "sir_l1")),
    "sparsification": (("sir_l1", "topk"), ("sir_bce", "topk"), ("sir_l1", "threshold"),
                       ("topk", "random")),
    "features": (("sir_bce", "label_box"), ("sir_bce", "fusion"), ("sir_bce", "points"),
                 ("sir_bce", "pointcloud"), ("sir_bce", "image_own"), ("image_own", "image")),
    "bc_transformer": (("bc_sir", "bc_topk"), ("bc_sir", "bc_image")),
    "predicted": (("sir_l1_on_predicted", "sir_l1"), ("fc_graph_on_predicted", "fc_graph"),
                  ("sir_predicted", "sir_bce"), ("fc_graph_predicted", "fc_graph"),
                  ("sir_predicted", "fc_graph_predicted")),
    "fidelity": (("sir_proprio", "sir_bce"), ("sir_shared", "sir_bce"), ("sir_bce", "sir_l1")),
}  # fmt: skip

#: A distractor setting: ``0`` (none) or ``"3-9"`` (the paper's protocol).
Setting = int | str


def _seed_index(key: Hashable) -> Hashable:
    """The training-seed index of an episode key (the bootstrap's cluster)."""
    return cast(tuple[Any, ...], key)[0]


def _setting(distractors: int) -> Setting:
    return 0 if distractors == 0 else "3-9"


@dataclass(frozen=True)
class SuiteResults:
    """Every done cell's metrics of one profile: ``cells[(row, seed)]``."""

    cells: dict[tuple[str, int], dict[str, Any]]

    def rows(self) -> list[str]:
        return sorted({r for r, _ in self.cells})

    def seeds(self, row: str) -> list[int]:
        return sorted(s for r, s in self.cells if r == row)

    def outcomes(self, row: str) -> dict[tuple[int, str, int, Setting], bool]:
        """``(seed index, task, evaluation seed, setting)`` → success; the seed index (not
        the seed) pairs rows trained with the same number of seeds."""
        out = {}
        for i, seed in enumerate(self.seeds(row)):
            for ep in self.cells[(row, seed)]["episodes"]:
                key = (i, ep["task"], int(ep["eval_seed"]), _setting(int(ep["distractors"])))
                out[key] = bool(ep["success"])
        return out

    def rate(
        self, row: str, setting: Setting = 0, family: str | None = None
    ) -> tuple[Interval, dict[int, float]] | None:
        """Pooled Wilson interval of ``row`` (over its seeds and the family's tasks, or all
        tasks) and each seed's rate; ``None`` without episodes."""
        per_seed: dict[int, tuple[int, int]] = {}
        for seed in self.seeds(row):
            eps = [
                e
                for e in self.cells[(row, seed)]["episodes"]
                if _setting(int(e["distractors"])) == setting
                and (family is None or e["family"] == family)
            ]
            if eps:
                per_seed[seed] = (sum(bool(e["success"]) for e in eps), len(eps))
        if not per_seed:
            return None
        return pooled_wilson(per_seed), {s: k / n for s, (k, n) in per_seed.items()}

    def families(self) -> list[str]:
        return sorted(
            {e["family"] for m in self.cells.values() for e in m["episodes"]},
            key=lambda f: (
                ("lift", "stack", "place", "topple", f).index(f)
                if f in ("lift", "stack", "place", "topple")
                else 4
            ),
        )

    def compare(self, a: str, b: str, setting: Setting = 0) -> PairedDifference | None:
        """rate(a) − rate(b) on the shared episodes of ``setting``; ``None`` when a row has
        no results."""
        if not self.seeds(a) or not self.seeds(b):
            return None
        oa: dict[Hashable, bool] = {k: v for k, v in self.outcomes(a).items() if k[3] == setting}
        ob: dict[Hashable, bool] = {k: v for k, v in self.outcomes(b).items() if k[3] == setting}
        if not set(oa) & set(ob):
            return None
        return paired_difference(
            oa, ob, name_a=ROWS[a].label, name_b=ROWS[b].label, cluster=_seed_index
        )

    def drop(self, row: str) -> PairedDifference | None:
        """rate without − rate with distractors, paired by (seed, task, evaluation seed)."""
        o = self.outcomes(row)
        clean: dict[Hashable, bool] = {k[:3]: v for k, v in o.items() if k[3] == 0}
        with_d: dict[Hashable, bool] = {k[:3]: v for k, v in o.items() if k[3] == "3-9"}
        if not set(clean) & set(with_d):
            return None
        label = ROWS[row].label
        return paired_difference(
            clean,
            with_d,
            name_a=f"{label} (0)",
            name_b=f"{label} (3-9)",
            cluster=_seed_index,
        )


def load_results(folder: Path, profile: str) -> SuiteResults:
    """The per-cell JSON files in ``folder`` (``<row>_seed<k>.json``). A cell's episodes on
    predicted scene graphs (its ``predicted`` entry) become the cells of those rows
    (:attr:`~benchmarks.suite.profiles.Row.evaluated_from`), same seed.

    Raises:
        ValueError: a file that is not a cell of ``profile`` or of a known row (named).
    """
    cells: dict[tuple[str, int], dict[str, Any]] = {}
    for path in sorted(Path(folder).glob("*_seed*.json")):
        data = read_json(path)
        if not isinstance(data, dict) or "episodes" not in data or "row" not in data:
            raise ValueError(f"{path}: not a suite cell's metrics (no 'row'/'episodes')")
        if data.get("profile") != profile:
            raise ValueError(f"{path}: a cell of profile {data.get('profile')!r}, not {profile!r}")
        if data["row"] not in ROWS:
            raise ValueError(f"{path}: unknown row {data['row']!r}; rows: {sorted(ROWS)}")
        seed = int(data["seed"])
        cells[(str(data["row"]), seed)] = data
        for row, episodes in (data.get("predicted") or {}).items():
            if ROWS.get(row) is None or ROWS[row].evaluated_from != data["row"]:
                raise ValueError(
                    f"{path}: 'predicted' holds row {row!r}, which does not evaluate "
                    f"{data['row']!r}'s checkpoints"
                )
            cells[(row, seed)] = {
                **data, "row": row, "label": ROWS[row].label, "episodes": episodes,
                "predicted": {}, "explanations": [], "top_nodes": {}, "wall_s": {},
            }  # fmt: skip
    return SuiteResults(cells)


# -- markdown ----------------------------------------------------------------------------------
def _cell_text(found: tuple[Interval, dict[int, float]] | None) -> str:
    if found is None:
        return "–"
    iv, per_seed = found
    seeds = " / ".join(f"{100 * r:.0f}" for r in per_seed.values())
    return f"{iv.format(decimals=1)} <br><sub>seeds {seeds}</sub>"


def success_table(results: SuiteResults, rows: Sequence[str], setting: Setting = 0) -> str:
    fams = results.families()
    head = "| model | " + " | ".join(fams) + " | all |"
    lines = [head, "|---|" + "---|" * (len(fams) + 1)]
    for row in rows:
        cells = [_cell_text(results.rate(row, setting, f)) for f in fams]
        cells.append(_cell_text(results.rate(row, setting)))
        lines.append(f"| {ROWS[row].label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _comparisons(results: SuiteResults, pairs: Sequence[tuple[str, str]]) -> list[str]:
    out = []
    for a, b in pairs:
        diff = results.compare(a, b)
        if diff is not None:
            out.append(f"- {diff.text()}")
    return out


def distractor_table(results: SuiteResults, rows: Sequence[str]) -> str:
    lines = ["| model | 0 distractors | 3-9 distractors | drop (0 − 3-9) |", "|---|---|---|---|"]
    for row in rows:
        drop = results.drop(row)
        text = "–"
        if drop is not None:
            iv = drop.interval
            text = f"{100 * iv.estimate:+.1f} pp [{100 * iv.low:+.1f}, {100 * iv.high:+.1f}]" + (
                "" if drop.distinguishable() else " (not distinguishable)"
            )
        lines.append(
            f"| {ROWS[row].label} | {_cell_text(results.rate(row, 0))} | "
            f"{_cell_text(results.rate(row, '3-9'))} | {text} |"
        )
    return "\n".join(lines)


def _mean(values: list[float | None], weights: list[int]) -> float | None:
    pairs = [(v, w) for v, w in zip(values, weights) if v is not None and w > 0]
    if not pairs:
        return None
    return sum(v * w for v, w in pairs) / sum(w for _, w in pairs)


def _entries(
    results: SuiteResults, row: str, seed: int, key: str, setting: Setting
) -> list[dict[str, Any]]:
    """A cell's per-task ``key`` entries (``explanations``, ``grad_cam``) of one setting."""
    return [
        m
        for m in results.cells[(row, seed)].get(key, [])
        if _setting(int(m["distractors"])) == setting
    ]


def explanation_table(results: SuiteResults, rows: Sequence[str]) -> str:
    keys = (
        ("kept_fraction", "kept nodes"),
        ("consistency_mean", "C_expl"),
        ("precision", "precision"),
        ("recall", "recall"),
        ("distractor_entry_rate", "distractor entry"),
        ("instructed_drop_rate", "instructed dropped"),
    )
    lines = [
        "| model | distractors | seed | " + " | ".join(k[1] for k in keys) + " |",
        "|---|---|---|" + "---|" * len(keys),
    ]
    for row in rows:
        for setting in (0, "3-9"):
            for seed in results.seeds(row):
                ms = _entries(results, row, seed, "explanations", setting)
                if not ms:
                    continue
                weights = [int(m["scene_graphs"]) for m in ms]
                vals = [_mean([m[k] for m in ms], weights) for k, _ in keys]
                text = ["–" if v is None else f"{v:.2f}" for v in vals]
                cells = " | ".join(text)
                lines.append(f"| {ROWS[row].label} | {setting} | {seed} | {cells} |")
    return "\n".join(lines)


def grad_cam_table(
    results: SuiteResults, rows: Sequence[str], reference: str | Sequence[str]
) -> str:
    """Per attributed row, setting and seed: the Grad-CAM maps' mean relevant-mass share,
    its spread over maps and the chance level (relevant area), beside the sub-graph
    precision of each ``reference`` row (the SIR rows) on the same setting and seed index;
    empty without Grad-CAM results."""
    refs = [reference] if isinstance(reference, str) else list(reference)
    lines = [
        "| model | distractors | seed | maps | relevant-mass share | share std | chance "
        "(relevant area) | "
        + " | ".join(f"{ROWS[r].label} sub-graph precision" for r in refs)
        + " |",
        "|---|---|---|---|---|---|---|" + "---|" * len(refs),
    ]
    for row in rows:
        for setting in (0, "3-9"):
            for i, seed in enumerate(results.seeds(row)):
                ms = _entries(results, row, seed, "grad_cam", setting)
                if not ms:
                    continue
                weights = [int(m["maps"]) - int(m["zero_maps"]) for m in ms]
                share = _mean([m["share"] for m in ms], weights)
                std = _mean([m["share_std"] for m in ms], weights)
                area = _mean([m["relevant_area"] for m in ms], weights)
                values = [share, std, area]
                for ref_row in refs:
                    ref_seeds = results.seeds(ref_row)
                    ref = (
                        _entries(results, ref_row, ref_seeds[i], "explanations", setting)
                        if i < len(ref_seeds)
                        else []
                    )
                    values.append(
                        _mean([m["precision"] for m in ref], [int(m["scene_graphs"]) for m in ref])
                    )
                text = ["–" if v is None else f"{v:.2f}" for v in values]
                maps = sum(int(m["maps"]) for m in ms)
                lines.append(
                    f"| {ROWS[row].label} | {setting} | {seed} | {maps} | "
                    + " | ".join(text)
                    + " |"
                )
    return "\n".join(lines) if len(lines) > 2 else ""


def top_nodes_table(results: SuiteResults, row: str) -> str:
    seeds = results.seeds(row)
    if not seeds:
        return ""
    top = results.cells[(row, seeds[0])].get("top_nodes", {})
    lines = ["| task | view | five most relevant nodes (p) |", "|---|---|---|"]
    for task in sorted(top):
        for view, nodes in top[task].items():
            text = ", ".join(f"{n} {p:.2f}" for n, p in nodes)
            lines.append(f"| {task} | {view} | {text} |")
    return "\n".join(lines)


def _header(results: SuiteResults, rows: Sequence[str]) -> str:
    ms = [m for (r, _), m in results.cells.items() if r in rows]
    if not ms:
        return "_Not run yet._"
    # A row evaluated from another's checkpoints trains nothing: its cell is that row's.
    trained = {(ROWS[r].evaluated_from or r, k) for (r, k) in results.cells if r in rows}
    commits = sorted({m.get("commit", "?") for m in ms})
    machines = sorted({m.get("machine", "?") for m in ms})
    wall = sum(sum(m.get("wall_s", {}).values()) for m in ms)
    done = len(trained)
    return (
        f"{done} {'cell' if done == 1 else 'cells'}; commit {', '.join(commits)}; "
        f"machine {'; '.join(machines)}; "
        f"wall time {wall / 3600:.2f} h (training + evaluation, summed over cells)."
    )


def _experiment(name: str, rows: Sequence[str], results: SuiteResults) -> list[str]:
    """One experiment's tables (below its header)."""
    out: list[str] = []
    if not any(results.seeds(r) for r in rows):
        out += ["Rows: " + ", ".join(ROWS[r].label for r in rows) + ".", ""]
        return out
    if name == "distractors":
        out += [distractor_table(results, rows), ""]
        return out
    if name == "explanations":
        out += [explanation_table(results, rows), ""]
        attributed = [r for r in ROWS if ROWS[r].grad_cam and results.seeds(r)]
        # beside every SIR row of the experiment (the paper's L1 and the BCE form)
        cams = grad_cam_table(results, attributed, [r for r in rows if r in SIR_ROWS])
        if cams:
            out += ["Pixel attributions (Grad-CAM on the last ResNet stage, target: the "
                    "executed action chunk projected on itself) against the kept "
                    "sub-graph; relevant = the instruction's objects, robot and gripper:",
                    "", cams, ""]  # fmt: skip
        for row in rows[:1]:
            table = top_nodes_table(results, row)
            if table:
                out += [f"Five most relevant nodes per task, {ROWS[row].label}, seed "
                        f"{results.seeds(row)[0]}:", "", table, ""]  # fmt: skip
        return out
    out += [success_table(results, rows), ""]
    lines = _comparisons(results, COMPARISONS.get(name, ()))
    if lines:
        out += ["Paired differences:", "", *lines, ""]
    notes = [f"- {ROWS[r].label}: {ROWS[r].note}" for r in rows if ROWS[r].note]
    if notes:
        out += ["Rows:", "", *notes, ""]
    return out


@dataclass(frozen=True)
class Reading:
    """A hand-written reading of one experiment's table.

    Attributes:
        cells: the done cells (``row/seed<k>``) the reading was written for.
        text: the reading (markdown).
    """

    cells: frozenset[str]
    text: str


def load_readings(path: Path) -> dict[str, Reading]:
    """The readings in ``path``: ``## <experiment>`` sections, each starting with a line
    ``cells: <row>/seed<k> ...`` (the done cells it was written for) and then its text.
    No file: no readings.

    Raises:
        ValueError: an unknown experiment, a repeated one, a section without its
            ``cells:`` line, a malformed cell name or text before the first section
            (named with the file and line).
    """
    if not Path(path).is_file():
        return {}
    out: dict[str, Reading] = {}
    current: str | None = None
    cells: frozenset[str] | None = None
    body: list[str] = []

    def close() -> None:
        if current is not None:
            assert cells is not None
            out[current] = Reading(cells, "\n".join(body).strip())

    for number, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        where = f"{path}:{number}"
        if line.startswith("## "):
            close()
            current, cells, body = line[3:].strip(), None, []
            if current not in EXPERIMENTS:
                raise ValueError(f"{where}: unknown experiment {current!r}; experiments: "
                                 f"{list(EXPERIMENTS)}")  # fmt: skip
            if current in out:
                raise ValueError(f"{where}: experiment {current!r} has a reading already")
        elif current is None:
            if line.strip():
                raise ValueError(f"{where}: text before the first '## <experiment>' line")
        elif cells is None:
            if not line.strip():
                continue
            if not line.startswith("cells:"):
                raise ValueError(f"{where}: a reading starts with 'cells: <row>/seed<k> ...' "
                                 f"(the cells it was written for), got {line[:60]!r}")  # fmt: skip
            names = line[len("cells:") :].split()
            for name in names:
                row, _, seed = name.partition("/seed")
                if row not in ROWS or not seed.isdigit():
                    raise ValueError(f"{where}: {name!r} is not a cell (<row>/seed<k>)")
            cells = frozenset(names)
        else:
            body.append(line)
    if current is not None and cells is None:
        raise ValueError(f"{path}: the reading of {current!r} has no 'cells:' line")
    close()
    return out


def _reading(reading: Reading, done: set[str]) -> list[str]:
    """A reading's lines, with a warning where the table's cells are not those it read."""
    out = ["Reading:", "", reading.text, ""]
    if done != set(reading.cells):
        new, gone = sorted(done - reading.cells), sorted(reading.cells - done)
        parts = [f"the table now also has {', '.join(new)}"] if new else []
        parts += [f"{', '.join(gone)} no longer done"] if gone else []
        out += [f"> This reading was written for other cells than the table's: "
                f"{'; '.join(parts)}.", ""]  # fmt: skip
    return out


def render_markdown(
    profile: Profile,
    experiments: Sequence[str],
    results: SuiteResults,
    readings: dict[str, Reading] | None = None,
) -> str:
    """``docs/results.md``: one section per experiment, each with its hand-written reading
    from ``readings`` where there is one (flagged when the table has other cells than the
    reading was written for)."""
    readings = readings or {}
    out = [
        f"# Benchmarks suite: profile `{profile.name}`",
        "",
        "Generated by `python -m benchmarks.suite report --profile "
        f"{profile.name}` from `benchmarks/results/suite/{profile.name}/` (made by "
        f"`python -m benchmarks.suite run --profile {profile.name}`; `make bench-suite`).",
        "",
        f"Profile: {len(profile.tasks)} instructions ({', '.join(profile.tasks)}); "
        f"{profile.demos_per_task} demos per task; {profile.epochs} epochs "
        + (
            f"({profile.image_epochs} for image and point-cloud rows"
            if profile.row_epochs("pointcloud") == profile.image_epochs
            else f"({profile.image_epochs} for image rows, {profile.row_epochs('pointcloud')} "
            "for point-cloud rows"
        )
        + (
            f"; image rows with `{' '.join(profile.image_overrides)}`"
            if profile.image_overrides
            else ""
        )
        + f"); training seeds {list(profile.seeds)}; "
        f"{profile.episodes} evaluation episodes per (task, seed, distractor setting), "
        "evaluation seeds disjoint from the collection's, the same for every row; "
        + (
            "horizons "
            + ", ".join(f"{k} {v}" for k, v in profile.horizons.items())
            + " control steps"
            if profile.horizons
            else "the environments' default horizons"
        )
        + f". Sizes: {profile.description}.",
        "",
        "A cell: success in percent, Wilson 95 % interval of the episodes pooled over the "
        "training seeds, (n = episodes), and each seed's rate. A comparison: the paired "
        "difference in percentage points with a bootstrap 95 % interval (training seeds, "
        "then episodes, resampled).",
        "",
    ]
    for name in experiments:
        rows = profile.experiment_rows(name)
        out += [f"## {EXPERIMENTS[name].title}", "", _header(results, rows), ""]
        out += _experiment(name, rows, results)
        if name in readings:
            done = {f"{r}/seed{s}" for r in rows for s in results.seeds(r)}
            out += _reading(readings[name], done)
    return "\n".join(out).rstrip() + "\n"


# -- figures -----------------------------------------------------------------------------------
def success_figure(results: SuiteResults, rows: Sequence[str], title: str, path: Path) -> bool:
    """Bars of each row's overall success with its interval; ``False`` without results."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    found = [(r, results.rate(r)) for r in rows]
    found = [(r, f) for r, f in found if f is not None]
    if not found:
        return False
    fig, ax = plt.subplots(figsize=(1.2 + 0.9 * len(found), 3.2))
    for i, (_, f) in enumerate(found):
        assert f is not None
        iv = f[0]
        ax.bar(i, 100 * iv.estimate, color="#4c72b0")
        ax.errorbar(
            i,
            100 * iv.estimate,
            yerr=[[100 * (iv.estimate - iv.low)], [100 * (iv.high - iv.estimate)]],
            color="black",
            capsize=4,
        )
        ax.scatter([i] * len(f[1]), [100 * v for v in f[1].values()], color="#dd8452", zorder=3)
    ax.set_xticks(range(len(found)), [ROWS[r].label for r, _ in found], rotation=30, ha="right")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


#: The cells a suite's explanations page was built from, as a comment in its ``<head>``.
_PAGE_CELLS = re.compile(r"<!-- suite cells: ([^>]*?) -->")


def page_cells(page: Path) -> list[str] | None:
    """The cells (``row/seed<k>``) an explanations page written by :func:`explanations_html`
    was built from; ``None`` when there is no such page or it does not say."""
    if not Path(page).is_file():
        return None
    found = _PAGE_CELLS.search(Path(page).read_text(encoding="utf-8", errors="replace"))
    return found.group(1).split() if found else None


def explanations_html(
    profile: Profile,
    root: Path,
    out: Path,
    max_timeline_episodes: int = 8,
    done: Sequence[str] = (),
) -> Path | None:
    """The explanations experiment as one HTML page (:func:`sir_pyg.explain.build_report`)
    from the rollouts of its rows' cells under ``root`` (the run directory; rollouts are not
    kept in git): success tables, explanation metrics, most relevant nodes, figures and a
    timeline of the first ``max_timeline_episodes`` episodes, explanation graphs of the first
    recorded task of each family, written to ``out`` (the
    self-contained page only: its figures are inlined, the report's other files are not
    kept), with the cells it saw in a comment (:func:`page_cells`).

    A page already at ``out`` is replaced only by one that sees every cell it saw (for a
    page that does not say, every cell of ``done``, the finished cells as ``row/seed<k>``):
    a fresh clone holds the committed results of cells whose rollouts stayed on another
    machine, and a page of its own few rollouts must not overwrite the page of all of them.
    A page built without some cells of ``done`` names them at its top.

    Returns:
        The page (rebuilt or kept), or ``None`` when there is none and no cell of those rows
        has rollouts.
    """
    import tempfile

    from benchmarks.suite.runner import ROLLOUTS
    from sir_pyg.explain.records import load_records
    from sir_pyg.explain.report import build_report

    rows = profile.experiment_rows("explanations")
    found = {
        f"{row}/seed{seed}": path
        for row in rows
        for seed in profile.seeds
        if (path := Path(root) / "cells" / row / f"seed{seed}" / ROLLOUTS).is_file()
    }
    out = Path(out)
    if out.is_file():
        seen = page_cells(out)
        if not set(seen if seen is not None else done) <= set(found):
            return out
    if not found:
        return None
    records = load_records(list(found.values()))
    # explanation graphs for a few tasks, the first recorded one of each family: one per
    # (model, task) would make the page tens of MB; the tables keep every task
    family = {r.task: r.family for r in records}
    firsts: dict[str, str] = {}
    for task in profile.tasks:
        if task in family:
            firsts.setdefault(family[task], task)
    figure_tasks = sorted(firsts.values()) or None
    with tempfile.TemporaryDirectory(prefix="suite_explanations_") as tmp:
        page = build_report(
            records,
            tmp,
            title=f"Benchmarks suite ({profile.name}): {EXPERIMENTS['explanations'].title}",
            max_frames_per_episode=0,
            max_timeline_episodes=max_timeline_episodes,
            dpi=60,
            figure_tasks=figure_tasks,
        )
        html = Path(page).read_text(encoding="utf-8")
        marker = f"<!-- suite cells: {' '.join(sorted(found))} -->"
        if "</head>" in html:
            html = html.replace("</head>", marker + "</head>", 1)
        else:
            html += marker
        absent = sorted(set(done) - set(found))
        if absent:
            # finished cells whose rollouts are on another machine: their metrics are in
            # the suite's tables, not on this page, and the reader must not take it as whole
            note = (
                "<p><b>Finished cells without rollouts where this page was built (their "
                f"numbers are in the suite's tables, not here):</b> {', '.join(absent)}</p>"
            )
            html = html.replace("<body>", "<body>" + note, 1) if "<body>" in html else note + html
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(html, encoding="utf-8")
    return out


def write_report(
    profile: Profile,
    experiments: Sequence[str],
    results_dir: Path,
    doc: Path | None = None,
    figures: Path | None = None,
    root: Path | None = None,
) -> Path:
    """Write ``docs/results.md`` and ``docs/figures/`` (for the published results folder,
    ``benchmarks/results/suite/<profile>``; beside any other folder's JSON), or ``doc`` and
    ``figures``, and ``summary.json`` (the tables' numbers) beside the per-cell JSON. With
    the run directory ``root``, the explanations experiment's HTML page goes to
    ``<figures>/suite_<profile>_explanations.html`` (:func:`explanations_html`).

    Returns:
        The markdown file.
    """
    results = load_results(results_dir, profile.name)
    default = REPO / "benchmarks" / "results" / "suite" / profile.name
    if Path(results_dir).resolve() == default.resolve():  # the published results
        doc = doc or REPO / "docs" / "results.md"
        figures = figures or REPO / "docs" / "figures"
    else:  # another run's results: its report stays beside them
        doc = doc or Path(results_dir) / "results.md"
        figures = figures or Path(results_dir) / "figures"
    readings = load_readings(Path(results_dir) / READINGS)
    text = render_markdown(profile, experiments, results, readings)
    figs = []
    for name in experiments:
        if name in ("explanations",):
            continue
        rows = profile.experiment_rows(name)
        path = figures / f"suite_{profile.name}_{name}.png"
        if success_figure(results, rows, EXPERIMENTS[name].title, path):
            figs.append((name, path))
    if figs:
        text += (
            "\n## Figures\n\n"
            + "\n".join(f"![{EXPERIMENTS[n].title}]({_relative(p, doc.parent)})" for n, p in figs)
            + "\n"
        )
    page: Path | None = None
    html = figures / f"suite_{profile.name}_explanations.html"
    if root is not None and "explanations" in experiments:
        rows = profile.experiment_rows("explanations")
        done = [f"{r}/seed{k}" for (r, k) in results.cells if r in rows]
        page = explanations_html(profile, root, html, done=done)
    elif "explanations" in experiments and html.is_file():
        page = html
    if page is not None:
        seen = page_cells(page)
        text += (
            "\nThe explanations experiment as one page (metrics, most relevant nodes, "
            "explanation graphs, sub-graph timelines"
            + (f"; cells {', '.join(seen)}" if seen else "")
            + f"): [{page.name}]({_relative(page, doc.parent)}).\n"
        )
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text(text, encoding="utf-8")
    summary: dict[str, Any] = {"profile": profile.name, "experiments": {}}
    for name in experiments:
        rows = profile.experiment_rows(name)
        summary["experiments"][name] = {
            "success": {
                r: (found[0].to_dict() if (found := results.rate(r)) else None) for r in rows
            },
            "comparisons": [
                d.to_dict()
                for a, b in COMPARISONS.get(name, ())
                if (d := results.compare(a, b)) is not None
            ],
            "drops": {
                r: (d.to_dict() if (d := results.drop(r)) else None)
                for r in rows
                if EXPERIMENTS[name].distractors
            },
        }
    Path(results_dir).mkdir(parents=True, exist_ok=True)
    (Path(results_dir) / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return doc


def _relative(path: Path, base: Path) -> str:
    try:
        return str(path.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(path)
