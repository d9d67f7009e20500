"""Plots, TensorBoard logging, the HTML report (checked in headless chromium) and the CLI."""

from __future__ import annotations

import base64
import io
import json
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from explain_factory import episode_a, episode_b, image_episode, record_dict, write_jsonl
from matplotlib.container import ErrorbarContainer
from matplotlib.figure import Figure
from PIL import Image

from sir_pyg.explain import (
    build_report,
    figure_to_png,
    log_figures,
    plot_explanation_graph,
    plot_kept_nodes_per_seed,
    plot_success_vs_distractors,
    report_figures,
    rollout_explanation,
    save_figures,
    success_tables,
)
from sir_pyg.explain.cli import main
from sir_pyg.explain.report import PNG_SIGNATURE, top_nodes_cell
from sir_pyg.statistics import wilson_interval

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _png(path: Path, colour: tuple[int, int, int]) -> None:
    img = np.zeros((24, 32, 3), dtype=np.uint8)
    img[:, :16] = colour
    Image.fromarray(img).save(path)


def _run_dir(tmp_path: Path) -> Path:
    """A run directory with one JSONL (graph episodes with frames, an image episode)."""
    run = tmp_path / "run"
    (run / "frames").mkdir(parents=True)
    a = episode_a().to_json_dict()
    for i, plan in enumerate(a["plans"]):
        _png(run / "frames" / f"A_{i}.png", (200, 40 * i, 10))
        plan["frame"] = f"frames/A_{i}.png"
    b = episode_b(
        train_seed=1, success=False, failure="nan_action", distractors=1, distractor_names=["mug"]
    ).to_json_dict()
    b["plans"][1]["frame"] = "frames/missing.png"
    img0 = image_episode().to_json_dict()
    img3 = image_episode(distractors=3, episode_id="i3", success=False).to_json_dict()
    write_jsonl(run / "results.jsonl", [a, b, img0, img3])
    return run / "results.jsonl"


class _Collector(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tables: list[str] = []
        self.imgs: list[str] = []
        self.other_src: list[str] = []
        self.text: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "table":
            self.tables.append(a.get("class") or "")
        if tag == "img":
            self.imgs.append(a.get("src") or "")
        elif tag in ("script", "link", "iframe") or (tag != "img" and "src" in a):
            self.other_src.append(tag)

    def handle_data(self, data: str) -> None:
        self.text.append(data)


def _check_dom(dom: str) -> _Collector:
    col = _Collector()
    col.feed(dom)
    assert col.tables.count("success-table") == 3  # 0, 1 and 3 distractors
    assert "metrics-table" in col.tables and "top-nodes-table" in col.tables
    assert col.tables.count("timeline") == 4
    assert not col.other_src, f"external or scripted assets: {col.other_src}"
    # success vs distractors + (explanation graph, kept bars) for one (model, task) + 4 frames
    assert len(col.imgs) == 1 + 2 + 4
    for src in col.imgs:
        assert src.startswith("data:image/png;base64,"), src[:40]
        data = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert data.startswith(PNG_SIGNATURE)
        with Image.open(io.BytesIO(data)) as im:
            im.verify()
    text = " ".join(col.text)
    assert "robot (0.90), gripper (0.90), cube (0.90)" in text  # kept names with weights
    assert "frame missing: frames/missing.png" in text
    assert "failure: nan_action" in text
    assert "no scene graph (policy without graphs)" in text
    # sir: 1 of 2 episodes over 2 seeds; image: 1 of 1 (one seed, an interval all the same)
    assert "50.0 [9.5, 90.5] n=2" in text and "100.0 [20.7, 100.0] n=1" in text
    assert "±" not in text.split("Explanations")[0]  # no std over seeds in the success part
    return col


def test_explanation_graph_plot_encodes_p() -> None:
    g = rollout_explanation(episode_a())
    fig = plot_explanation_graph(g, title="A")
    ax = fig.axes[0]
    # one line per edge with p > 0: the 5 of the 6 edges (cube-mug has p = 0)
    widths = sorted(round(line.get_linewidth(), 6) for line in ax.lines)
    expected = sorted(round(0.5 + 4 * p, 6) for p in g.edge_p.values() if p > 0)
    assert widths == expected
    sizes = ax.collections[0].get_sizes()
    ps = np.array([g.node_p[n] for n in g.nodes])
    assert np.allclose(sizes, 120 + 900 * ps)
    labels = [t.get_text() for t in ax.texts]
    assert "mug\n0.33" in labels and "robot\n1.00" in labels
    assert figure_to_png(fig).startswith(PNG_SIGNATURE)
    with pytest.raises(KeyError, match="no position for nodes"):
        plot_explanation_graph(g, layout={"robot": (0.0, 0.0)})


def test_kept_bars_and_success_plot() -> None:
    rates = {"0": {"robot": 1.0, "cube": 0.5}, "1": {"robot": 0.75}}
    fig = plot_kept_nodes_per_seed(rates, {"0": 0.6, "1": 0.4})
    ax = fig.axes[0]
    heights = [p.get_height() for p in ax.patches]
    assert heights == [100.0, 50.0, 75.0, 0.0]  # nodes ordered by mean p, bars per seed
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [
        "seed 0 (kept 60.0% of nodes)",
        "seed 1 (kept 40.0% of nodes)",
    ]
    recs = [episode_a(distractors=0), episode_a(distractors=3, episode_id="A3", success=False)]
    fig = plot_success_vs_distractors(success_tables(recs))
    (container,) = fig.axes[0].containers  # one errorbar per model
    assert isinstance(container, ErrorbarContainer)
    line = container.lines[0]
    assert np.asarray(line.get_xdata()).tolist() == [0, 3]
    assert np.asarray(line.get_ydata()).tolist() == [100.0, 0.0]
    # error bars: the Wilson interval of 1 of 1 and 0 of 1 episodes, in percent
    (bars,) = container.lines[2]
    ends = [[tuple(map(float, p)) for p in seg] for seg in bars.get_segments()]
    one, none = wilson_interval(1, 1), wilson_interval(0, 1)
    assert ends == [
        [(0.0, pytest.approx(100 * one.low)), (0.0, 100.0)],
        [(3.0, 0.0), (3.0, pytest.approx(100 * none.high))],
    ]


def test_report_figures_save_and_tensorboard(tmp_path: Path) -> None:
    figs = report_figures([episode_a(), episode_b(), image_episode()])
    assert sorted(figs) == [
        "explanation/sir/lift_red_cube",
        "kept_nodes/sir/lift_red_cube",
        "success_vs_distractors",
    ]
    paths = save_figures(figs, tmp_path / "figs")
    assert paths["explanation/sir/lift_red_cube"].name == "explanation__sir__lift_red_cube.png"
    assert all(p.read_bytes().startswith(PNG_SIGNATURE) for p in paths.values())

    calls = []

    class Writer:
        def add_figure(self, tag, figure, global_step=None, close=True):
            calls.append((tag, type(figure), global_step, close))

    log_figures(Writer(), figs, global_step=7)
    assert calls == [("explain/" + t, Figure, 7, True) for t in figs]

    two = [episode_a(), episode_a(episode_id="ep9", task="stack_red_cube_green_cube")]
    assert sorted(report_figures(two, tasks=["stack_red_cube_green_cube"])) == [
        "explanation/sir/stack_red_cube_green_cube",
        "kept_nodes/sir/stack_red_cube_green_cube",
        "success_vs_distractors",
    ]
    assert sorted(report_figures(two, tasks=[])) == ["success_vs_distractors"]
    with pytest.raises(ValueError, match=r"`tasks`: no episode record of \['lift_mug'\]"):
        report_figures(two, tasks=["lift_mug"])

    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(log_dir=str(tmp_path / "tb")) as writer:
        log_figures(writer, report_figures([episode_a()]), global_step=1)
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))


def test_top_nodes_cell_format() -> None:
    cell = top_nodes_cell(
        {"left": [("robot", 1.0), ("cube", 0.5)], "right": [("robot", 1.0), ("mug", 0.25)]}
    )
    assert cell == "robot (1.000)<br>cube (0.500) / mug (0.250)"


def test_build_report_outputs(tmp_path: Path) -> None:
    jsonl = _run_dir(tmp_path)
    out = tmp_path / "report"
    with pytest.warns(UserWarning, match="missing.png of plan step 10 is unreadable"):
        path = build_report([jsonl], out)
    assert path == out / "report.html"
    _check_dom(path.read_text(encoding="utf-8"))
    assert "| lift | lift_red_cube | – | 50.0 [9.5, 90.5] n=2 |" in (out / "tables.md").read_text()
    tables = json.loads((out / "tables.json").read_text())
    assert [t["distractors"] for t in tables["tables"]] == [0, 1, 3]
    explain = json.loads((out / "explain.json").read_text())
    assert explain["top_nodes"]["sir"]["lift_red_cube"]["fusion"][0] == ["robot", 1.0]
    graph = explain["task_explanations"]["sir"]["lift_red_cube"]
    assert graph["num_scene_graphs"] == 8
    assert "| sir | lift_red_cube | 1 | 2 | 8 |" in (out / "explain.md").read_text()
    assert len(list((out / "figures").glob("*.png"))) == 3
    # frames limited per episode, evenly spread: first and last of A's four
    with pytest.warns(UserWarning, match="missing.png"):
        limited = build_report([jsonl], tmp_path / "r2", max_frames_per_episode=2)
    assert limited.read_text().count('class="frame"') == 2


def test_report_of_image_policies_only(tmp_path: Path) -> None:
    path = build_report([image_episode(), image_episode(episode_id="i2", success=False)], tmp_path)
    text = path.read_text()
    assert "No episode recorded scene graphs" in text
    assert text.count('class="success-table"') == 1
    with pytest.raises(ValueError, match="no episode records"):
        build_report([], tmp_path)


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    jsonl = _run_dir(tmp_path)
    extra = write_jsonl(tmp_path / "more.jsonl", [record_dict(model="topk", episode_id="t0")])
    with pytest.warns(UserWarning):
        assert main([str(jsonl), str(extra), "--out", str(tmp_path / "o"), "--title", "T"]) == 0
    assert "5 episodes ->" in capsys.readouterr().out
    html = (tmp_path / "o" / "report.html").read_text()
    assert "<title>T</title>" in html and "topk" in html
    bad = write_jsonl(tmp_path / "bad.jsonl", [record_dict(), record_dict(steps="x")])
    assert main([str(bad), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:2: key 'steps'" in err
    assert not (tmp_path / "o2").exists()
    with pytest.raises(SystemExit):
        main([str(jsonl)])  # --out is required


def _chromium(*args: str) -> subprocess.CompletedProcess[str]:
    assert CHROMIUM is not None
    return subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", *args],
        capture_output=True,
        text=True,
        timeout=90,
        check=True,
    )


@pytest.mark.skipif(
    CHROMIUM is None,
    reason="chromium is not installed (Debian: `apt-get install -y chromium`)",
)
def test_report_renders_in_headless_chromium(tmp_path: Path) -> None:
    jsonl = _run_dir(tmp_path)
    with pytest.warns(UserWarning):
        path = build_report([jsonl], tmp_path / "report")
    profile = f"--user-data-dir={tmp_path / 'profile'}"
    dom = _chromium(profile, "--dump-dom", path.resolve().as_uri()).stdout
    assert "<html" in dom[:200] and dom.rstrip().endswith("</html>")
    _check_dom(dom)
    shot = tmp_path / "shot.png"
    _chromium(profile, f"--screenshot={shot}", "--window-size=1200,1600", path.resolve().as_uri())
    with Image.open(shot) as im:
        pixels = np.asarray(im.convert("RGB"))
    assert pixels.shape[:2] == (1600, 1200)
    # not blank: many colours, and not a single flat background
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50
    assert pixels.std() > 10
