"""Explanation graphs (eq. 3) and metrics on hand-made records with hand-computed answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from explain_factory import episode_a, episode_b, image_episode, parse_record, record_dict, view

from sir_pyg.explain import (
    distractor_entry,
    explanation_consistency,
    explanation_graph,
    explanation_metrics,
    instructed_drop,
    kept_fraction_per_seed,
    most_relevant_nodes,
    node_keep_rates_per_seed,
    rollout_consistency,
    rollout_explanation,
    subgraph_prf1,
    task_explanation,
    top_nodes_by_task,
)
from sir_pyg.explain.records import ViewGraph


def test_node_p_counts_only_scene_graphs_containing_the_node() -> None:
    g = rollout_explanation(episode_a())
    assert g.nodes == ("cube", "gripper", "mug", "robot")
    assert g.num_scene_graphs == 4
    assert g.node_p == pytest.approx({"robot": 1.0, "gripper": 0.75, "cube": 2 / 3, "mug": 1 / 3})
    # mug is absent at step 10: 1 of its 3 graphs, not 1 of all 4
    assert g.p_node("mug") == pytest.approx(1 / 3)
    assert dict(zip(g.nodes, g.node_present.tolist())) == {
        "cube": 3,
        "gripper": 4,
        "mug": 3,
        "robot": 4,
    }


def test_edge_p_pairs_of_kept_nodes() -> None:
    g = rollout_explanation(episode_a())
    assert g.edge_p == pytest.approx(
        {
            ("gripper", "robot"): 3 / 4,
            ("cube", "robot"): 2 / 3,
            ("cube", "gripper"): 1 / 3,
            ("mug", "robot"): 1 / 3,
            ("gripper", "mug"): 1 / 3,
            ("cube", "mug"): 0.0,  # together at steps 0 and 30, never both kept
        }
    )
    assert g.p_edge("robot", "cube") == g.p_edge("cube", "robot")
    assert np.array_equal(g.edge_present, g.edge_present.T)
    with pytest.raises(KeyError, match="no self edges"):
        g.p_edge("cube", "cube")
    with pytest.raises(KeyError, match="'plate' is not in the explanation graph"):
        g.p_node("plate")


def test_edges_never_together_are_absent() -> None:
    rec = parse_record(
        record_dict(
            plans=[
                {"step": 0, "views": {"v": view(["a", "b"], [True, True])}},
                {"step": 1, "views": {"v": view(["a", "c"], [True, True])}},
            ]
        )
    )
    g = rollout_explanation(rec)
    assert set(g.edge_p) == {("a", "b"), ("a", "c")}
    with pytest.raises(KeyError, match="never occurred in one scene graph"):
        g.p_edge("b", "c")


def test_views_pooled_by_name_or_selected() -> None:
    rec = episode_b()
    pooled = rollout_explanation(rec)
    assert pooled.num_scene_graphs == 4
    assert pooled.node_p == pytest.approx({"robot": 1.0, "cube": 1 / 3, "mug": 1 / 2})
    assert pooled.edge_p == pytest.approx(
        {("cube", "robot"): 1 / 3, ("mug", "robot"): 1 / 2, ("cube", "mug"): 0.0}
    )
    left = rollout_explanation(rec, view="left")
    assert left.num_scene_graphs == 2
    assert left.node_p == pytest.approx({"robot": 1.0, "cube": 1 / 2})


def test_task_explanation_sums_counts_over_episodes_and_filters() -> None:
    a, b = episode_a(), episode_b()
    other_task = episode_a(task="stack", episode_id="X")
    other_model = episode_b(model="topk")
    g = task_explanation([a, b, other_task, other_model], task="lift_red_cube", model="sir")
    assert g.num_scene_graphs == 8
    # robot 8/8; cube (2+1)/(3+3); mug (1+1)/(3+2): counts add, p values are not averaged
    assert g.node_p["robot"] == 1.0
    assert g.node_p["cube"] == pytest.approx(3 / 6)
    assert g.node_p["mug"] == pytest.approx(2 / 5)
    assert g.edge_p[("cube", "robot")] == pytest.approx((2 + 1) / (3 + 3))
    seed1 = task_explanation([a, episode_b(train_seed=1)], "lift_red_cube", "sir", train_seed=1)
    assert seed1.num_scene_graphs == 4
    assert task_explanation([a], "lift_red_cube", "sir", distractors=0).num_scene_graphs == 0


def test_empty_explanation_graph() -> None:
    g = explanation_graph([])
    assert len(g) == 0 and g.node_p == {} and g.edge_p == {}
    assert rollout_explanation(image_episode()).num_scene_graphs == 0
    assert math.isnan(rollout_consistency(image_episode()))


def test_to_dict_counts() -> None:
    d = rollout_explanation(episode_a()).to_dict()
    assert d["num_scene_graphs"] == 4
    mug = next(n for n in d["nodes"] if n["name"] == "mug")
    assert (mug["kept"], mug["present"]) == (1, 3)
    edge = next(e for e in d["edges"] if (e["u"], e["v"]) == ("cube", "mug"))
    assert (edge["kept"], edge["present"], edge["p"]) == (0, 2, 0.0)


# --- C_expl (commented-out block of the LaTeX source) ---------------------------------------


@pytest.mark.parametrize(
    ("p", "expected"),
    [
        ([0.0, 0.0, 1.0, 1.0], 1.0),  # mu 0.5, sigma 0.5: p0 = 0.02, p1 = 0.98
        ([0.25, 0.75], 1.0),  # p0 = 0.25, p1 = 0.75 exactly: closed intervals
        ([0.25, 0.5, 0.75], 2 / 3),  # sigma 0.204: the middle node is inside one sigma
        ([0.1, 0.5, 0.9], 2 / 3),
        # mu - sigma = 0.0118 < 0.02: p0 clamps to 0.02 and takes 0.015 (unclamped: 0.5)
        ([0.01, 0.015, 0.03, 0.04], 0.75),
        # mu + sigma = 0.9958 > 0.98: p1 clamps to 0.98 and takes 0.99 (unclamped: 0.5)
        ([0.96, 0.97, 0.99, 1.0], 0.75),
        ([0.5, 0.5, 0.5], 1.0),  # sigma 0: intervals meet at mu; each node counted once
        ([1.0], 1.0),
    ],
)
def test_consistency_known_answers(p: list[float], expected: float) -> None:
    assert explanation_consistency(p) == pytest.approx(expected)


def test_consistency_of_rollout_a() -> None:
    # p = [1, 0.75, 2/3, 1/3]: mu 0.6875, sigma 0.2384 -> p0 0.449, p1 0.926 -> robot, mug
    assert rollout_consistency(episode_a()) == pytest.approx(0.5)
    # with edges: 10 values [1, .75, 2/3, 1/3, .75, 2/3, 1/3, 1/3, 1/3, 0]
    vals = np.array([1, 0.75, 2 / 3, 1 / 3, 0.75, 2 / 3, 1 / 3, 1 / 3, 1 / 3, 0])
    mu, sd = vals.mean(), vals.std()
    expected = np.mean((vals <= max(mu - sd, 0.02)) | (vals >= min(mu + sd, 0.98)))
    assert rollout_consistency(episode_a(), include_edges=True) == pytest.approx(expected)


def test_consistency_rejects_bad_input() -> None:
    assert math.isnan(explanation_consistency([]))
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        explanation_consistency([0.5, 1.5])


def test_consistency_invariant_to_order_and_duplication() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = rng.random(rng.integers(1, 12))
        c = explanation_consistency(p)
        assert 0.0 <= c <= 1.0
        assert explanation_consistency(p[::-1]) == c
        assert explanation_consistency(np.concatenate([p, p])) == pytest.approx(c)


# --- most relevant nodes, kept fractions ----------------------------------------------------


def test_most_relevant_nodes_ties_by_name() -> None:
    rec = parse_record(
        record_dict(
            plans=[
                {"step": 0, "views": {"v": view(["z", "b", "a", "c"], [True, True, True, False])}}
            ]
        )
    )
    g = rollout_explanation(rec)
    assert most_relevant_nodes(g, k=3) == [("a", 1.0), ("b", 1.0), ("z", 1.0)]
    assert most_relevant_nodes(g, k=5)[-1] == ("c", 0.0)


def test_top_nodes_per_view_and_pooled() -> None:
    recs = [episode_b(), image_episode()]
    per_view = top_nodes_by_task(recs, k=2)
    assert list(per_view) == [("sir", "lift_red_cube")]  # the image model has no graphs
    assert per_view[("sir", "lift_red_cube")] == {
        "left": [("robot", 1.0), ("cube", 0.5)],
        "right": [("robot", 1.0), ("mug", 0.5)],
    }
    pooled = top_nodes_by_task(recs, k=3, per_view=False)[("sir", "lift_red_cube")]
    assert pooled["all"] == [("robot", 1.0), ("mug", 0.5), ("cube", pytest.approx(1 / 3))]


def test_kept_fraction_and_node_rates_per_seed() -> None:
    a0 = episode_a()  # kept fractions 3/4, 2/3, 3/3, 2/4
    b1 = episode_b(train_seed=1, episode_id="B1")  # 2/2, 2/3, 1/2, 1/2
    frac = kept_fraction_per_seed([a0, b1, image_episode()])
    assert frac == {
        ("sir", "lift_red_cube"): {
            "0": pytest.approx(np.mean([3 / 4, 2 / 3, 1, 1 / 2])),
            "1": pytest.approx(np.mean([1, 2 / 3, 1 / 2, 1 / 2])),
        }
    }
    rates = node_keep_rates_per_seed([a0, b1], "sir", "lift_red_cube")
    assert list(rates) == ["0", "1"]
    assert rates["0"]["mug"] == pytest.approx(1 / 3)
    assert rates["1"]["cube"] == pytest.approx(1 / 3)


# --- beyond the paper: PRF1, instructed drops, distractor entries ---------------------------


def _g(names: list[str], kept: list[bool]) -> ViewGraph:
    return ViewGraph(tuple(names), tuple(kept), (0.0,) * len(names), (0.0,) * len(names))


def test_prf1_known_answers() -> None:
    rel = ["cube", "gripper", "robot", "plate"]  # plate is not in the graph: not counted
    g = _g(["robot", "gripper", "cube", "mug", "ball"], [True, False, True, True, False])
    assert subgraph_prf1(g, rel) == pytest.approx((2 / 3, 2 / 3, 2 / 3))
    p, r, f = subgraph_prf1(_g(["robot", "mug"], [False, False]), rel)
    assert math.isnan(p) and r == 0.0 and f == 0.0
    p, r, f = subgraph_prf1(_g(["mug", "ball"], [True, False]), rel)
    assert p == 0.0 and math.isnan(r) and f == 0.0
    assert all(math.isnan(x) for x in subgraph_prf1(_g(["mug"], [False]), rel))
    assert subgraph_prf1(_g(["robot", "cube", "mug"], [True, True, False]), rel) == (1.0, 1.0, 1.0)


def test_instructed_drop_and_distractor_entry() -> None:
    a = episode_a()  # instructed cube: kept at 0, 10, dropped at 30; mug distractor kept at 20
    assert instructed_drop(a) == (1, 3)
    assert distractor_entry(a) == (1, 3)
    b = episode_b(distractor_names=["mug"])  # mug in right view at 0 (kept) and 10 (dropped)
    assert distractor_entry(b) == (1, 2)
    assert distractor_entry(b, view="left") == (0, 0)
    assert instructed_drop(b) == (2, 3)
    two = parse_record(
        record_dict(
            distractor_names=["mug", "ball"],
            plans=[
                {"step": 0, "views": {"v": view(["robot", "mug", "ball"], [True, False, True])}},
                {"step": 1, "views": {"v": view(["robot", "mug", "ball"], [True, False, False])}},
                {"step": 2, "views": {"v": view(["robot", "cube"], [True, True])}},
            ],
        )
    )
    assert distractor_entry(two) == (1, 2)  # any kept distractor counts once per graph


def test_explanation_metrics_groups_and_values() -> None:
    a = episode_a()
    b = episode_b(distractors=0, distractor_names=[])
    rows = explanation_metrics([a, b, image_episode()])
    assert [(m.model, m.task, m.distractors) for m in rows] == [
        ("sir", "lift_red_cube", 0),
        ("sir", "lift_red_cube", 1),
    ]
    m1 = rows[1]  # episode A alone
    assert (m1.episodes, m1.scene_graphs) == (1, 4)
    assert m1.instructed_drop_rate == pytest.approx(1 / 3) and m1.instructed_present == 3
    assert m1.distractor_entry_rate == pytest.approx(1 / 3) and m1.distractor_graphs == 3
    assert m1.consistency_mean == pytest.approx(0.5) and m1.consistency_std == 0.0
    # per-graph PRF1 against {robot, gripper, cube} ∩ names, averaged over the 4 graphs
    prf = [subgraph_prf1(g, a.relevant) for g in (p.views["fusion"] for p in a.plans)]
    assert m1.precision == pytest.approx(np.mean([x[0] for x in prf]))
    assert m1.recall == pytest.approx(np.mean([x[1] for x in prf]))
    assert m1.f1 == pytest.approx(np.mean([x[2] for x in prf]))
    assert m1.kept_fraction == pytest.approx(np.mean([3 / 4, 2 / 3, 1, 1 / 2]))
    m0 = rows[0]
    assert m0.distractor_entry_rate is None and m0.distractor_graphs == 0
    assert m0.to_dict()["task"] == "lift_red_cube"
