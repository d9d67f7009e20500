"""Distractors: no overlaps, clear of the task, deterministic by seed, named nodes, experts."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from sir_pyg.envs.scene import (
    DISTRACTOR_CLEARANCE,
    DISTRACTOR_GAP,
    DISTRACTOR_OBJECTS,
    DISTRACTOR_RANGE,
    SCENE_OBJECTS,
)

pytest.importorskip("robosuite")

from sir_pyg.envs.make_env import TabletopTask, make_env
from sir_pyg.envs.tabletop import DistractorPlacementError, TabletopEnv

SEEDS = (0, 1, 2, 3)
DISTRACTOR_NAMES = {d.name for d in DISTRACTOR_OBJECTS}
#: One task per family; the place task's scene holds both marks.
FAMILY_TASKS = (
    "lift_red_cube",
    "stack_green_cube_blue_cylinder",
    "place_yellow_cylinder_purple_mark",
    "topple_blue_cylinder",
)


def _positions(env: TabletopTask) -> dict[str, np.ndarray]:
    return {o.name: env.env.object_pos(o.name) for o in env.env.object_specs}


def _footprint_gap(env: TabletopTask, a: str, b: str) -> float:
    """xy distance between two objects' footprints (negative: they overlap)."""
    pa, pb = env.env.object_pos(a), env.env.object_pos(b)
    ra, rb = env.env.spec(a).horizontal_radius, env.env.spec(b).horizontal_radius
    return float(np.linalg.norm(pa[:2] - pb[:2]) - ra - rb)


def _mark_gap(env: TabletopTask, obj: str, mark: str) -> float:
    """xy distance between an object's footprint and a mark's square."""
    p, c = env.env.object_pos(obj), env.env.mark_center(mark)
    d = np.maximum(np.abs(p[:2] - c[:2]) - env.env.mark(mark).half_size, 0.0)
    return float(np.linalg.norm(d) - env.env.spec(obj).horizontal_radius)


@pytest.fixture(scope="module")
def envs() -> Iterator[dict[tuple[str, int], TabletopTask]]:
    """Physics-only envs by (task, distractors), made on first use."""
    made: dict[tuple[str, int], TabletopTask] = {}
    yield made
    for env in made.values():
        env.close()


def _env(envs: dict[tuple[str, int], TabletopTask], task: str, n: int) -> TabletopTask:
    if (task, n) not in envs:
        envs[(task, n)] = make_env(task, seed=0, distractors=n, render=False)
    return envs[(task, n)]


def test_footprint_radius_matches_robosuite() -> None:
    for spec in SCENE_OBJECTS + DISTRACTOR_OBJECTS:
        assert spec.horizontal_radius == pytest.approx(spec.build().horizontal_radius)
    assert not DISTRACTOR_NAMES & {o.name for o in SCENE_OBJECTS}


@pytest.mark.parametrize("n", range(len(DISTRACTOR_OBJECTS) + 1))
def test_distractors_do_not_overlap_and_stay_on_the_table(
    envs: dict[tuple[str, int], TabletopTask], n: int
) -> None:
    env = _env(envs, "place_red_cube_purple_mark", n)
    names = [o.name for o in env.env.object_specs]
    assert names[: len(SCENE_OBJECTS)] == [o.name for o in SCENE_OBJECTS]
    assert names[len(SCENE_OBJECTS) :] == [d.name for d in DISTRACTOR_OBJECTS[:n]]
    centre = env.env.table_offset[:2]
    for seed in SEEDS:
        env.reset(seed=seed, observe=False)
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                gap = _footprint_gap(env, a, b)
                assert gap > 0.0, (seed, a, b, gap)
                if a in DISTRACTOR_NAMES or b in DISTRACTOR_NAMES:
                    assert gap >= DISTRACTOR_GAP - 1e-9, (seed, a, b, gap)
        for d in names[len(SCENE_OBJECTS) :]:
            p, r = env.env.object_pos(d), env.env.spec(d).horizontal_radius
            assert np.all(np.abs(p[:2] - centre) <= np.asarray(DISTRACTOR_RANGE) - r + 1e-9)
            # resting on the table top, upright
            assert p[2] == pytest.approx(
                env.env.table_height + env.env.spec(d).half_height, abs=3e-3
            )
            for mark in ("purple_mark", "navy_mark"):
                assert _mark_gap(env, d, mark) >= DISTRACTOR_GAP - 1e-9, (seed, d, mark)


@pytest.mark.parametrize("task", FAMILY_TASKS)
def test_distractors_keep_clear_of_the_instructed_objects_and_marks(
    envs: dict[tuple[str, int], TabletopTask], task: str
) -> None:
    env = _env(envs, task, len(DISTRACTOR_OBJECTS))
    assert env.env.keep_clear == {*env.spec.objects, *env.spec.targets}
    for seed in range(8):
        env.reset(seed=seed, observe=False)
        for d in DISTRACTOR_NAMES:
            for obj in env.spec.objects:
                assert _footprint_gap(env, d, obj) >= DISTRACTOR_CLEARANCE - 1e-9, (seed, d, obj)
            for mark in env.spec.targets:
                assert _mark_gap(env, d, mark) >= DISTRACTOR_CLEARANCE - 1e-9, (seed, d, mark)


def test_placement_is_deterministic_by_seed(envs: dict[tuple[str, int], TabletopTask]) -> None:
    task = "stack_red_cube_green_cube"
    a = _env(envs, task, 9)
    b = make_env(task, seed=0, distractors=9, render=False)  # a second, separate env
    try:
        a.reset(seed=5, observe=False)
        first = _positions(a)
        b.reset(seed=5, observe=False)
        for name, pos in _positions(b).items():
            np.testing.assert_array_equal(pos, first[name])
        a.reset(seed=6, observe=False)
        other = _positions(a)
        for d in DISTRACTOR_NAMES:
            assert np.linalg.norm(other[d][:2] - first[d][:2]) > 1e-6
        a.reset(seed=5, observe=False)  # the same seed again, in the same env
        for name, pos in _positions(a).items():
            np.testing.assert_array_equal(pos, first[name])
    finally:
        b.close()
    # adding distractors leaves the scene objects where they were
    plain = _env(envs, task, 0)
    plain.reset(seed=5, observe=False)
    for name, pos in _positions(plain).items():
        np.testing.assert_array_equal(pos, first[name])


def test_distractors_are_named_nodes_in_the_segmentation() -> None:
    env = make_env("place_red_cube_navy_mark", seed=0, distractors=9, image_size=96)
    try:
        table = env.env.segmentation_table.id_to_name
        assert set(table.values()) >= DISTRACTOR_NAMES
        assert len(set(table.values())) == len(table)
        for seed in (0, 1):
            obs = env.reset(seed=seed)
            assert obs is not None and obs.id_to_name == table
            assert not DISTRACTOR_NAMES & obs.relevant
            seen: set[str] = set()
            for frame in obs.cameras.values():
                seen |= {table[int(i)] for i in np.unique(frame.segmentation) if i}
            assert seen >= DISTRACTOR_NAMES, sorted(DISTRACTOR_NAMES - seen)
    finally:
        env.close()


def test_too_many_distractors_is_a_clear_error() -> None:
    with pytest.raises(
        ValueError, match=r"distractors=10 is more than fit on the table: at most 9"
    ):
        make_env("lift_red_cube", seed=0, distractors=10, render=False)
    with pytest.raises(ValueError, match="integer >= 0"):
        make_env("lift_red_cube", seed=0, distractors=-1, render=False)
    # a region too small for them: the placement itself says so
    with pytest.raises(DistractorPlacementError, match=r"'cyan_ball' \(1 of 9\) does not fit"):
        TabletopEnv(
            distractors=DISTRACTOR_OBJECTS,
            keep_clear=("red_cube",),
            distractor_range=(0.015, 0.015),  # narrower than any distractor
            has_renderer=False,
            has_offscreen_renderer=False,
        )
    with pytest.raises(ValueError, match=r"keep_clear names \['golden_mark'\]"):
        TabletopEnv(keep_clear=("golden_mark",), has_renderer=False, has_offscreen_renderer=False)


@pytest.mark.parametrize("task", FAMILY_TASKS)
def test_expert_succeeds_among_nine_distractors(
    envs: dict[tuple[str, int], TabletopTask], task: str
) -> None:
    from sir_pyg.envs.experts import run_expert_episode

    env = _env(envs, task, len(DISTRACTOR_OBJECTS))
    for seed in (0, 1, 2):
        assert run_expert_episode(env, seed), (task, seed)
