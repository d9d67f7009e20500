"""The task families beyond ``lift``: instructions, relevant sets, success checks, experts."""

from __future__ import annotations

import pytest

from sir_pyg.envs.scene import SCENE_MARKS
from sir_pyg.envs.tasks import FAMILIES, TASKS, get_task


def test_at_least_four_families_and_twelve_instructions() -> None:
    assert {"lift", "stack", "place", "topple"} <= set(FAMILIES)
    instructions = {t.instruction for t in TASKS.values()}
    assert len(instructions) == len(TASKS) >= 12
    assert {t.family for t in TASKS.values()} == set(FAMILIES)


def test_stack_instruction_and_relevant_set() -> None:
    spec = get_task("stack_red_cube_green_cube")
    assert spec.instruction == "stack the red cube on the green cube"
    assert spec.objects == ("red_cube", "green_cube") and spec.targets == ()
    assert spec.relevant == {"robot", "gripper", "red_cube", "green_cube"}
    assert spec.scene_marks == ()
    assert get_task("stack_green_cube_blue_cylinder").instruction == (
        "stack the green cube on the blue cylinder"
    )


def test_place_instruction_relevant_set_and_scene_marks() -> None:
    spec = get_task("place_blue_cylinder_navy_mark")
    assert spec.instruction == "put the blue cylinder on the navy mark"
    assert spec.objects == ("blue_cylinder",) and spec.targets == ("navy_mark",)
    assert spec.relevant == {"robot", "gripper", "blue_cylinder", "navy_mark"}
    assert spec.scene_marks == tuple(m.name for m in SCENE_MARKS)
    with pytest.raises(ValueError, match="1 mark"):
        FAMILIES["place"].task(("red_cube",))
    with pytest.raises(ValueError, match="choose from"):
        FAMILIES["place"].task(("red_cube",), ("golden_mark",))


def test_topple_instruction_and_relevant_set() -> None:
    spec = get_task("topple_yellow_cylinder")
    assert spec.instruction == "knock over the yellow cylinder"
    assert spec.relevant == {"robot", "gripper", "yellow_cylinder"}


def test_marks_are_nodes_only_in_the_scenes_that_name_them() -> None:
    pytest.importorskip("robosuite")
    from sir_pyg.envs.make_env import make_env

    place = make_env("place_red_cube_purple_mark", seed=0, render=False)
    lift = make_env("lift_red_cube", seed=0, render=False)
    try:
        names = place.env.segmentation_table.names
        assert {"purple_mark", "navy_mark"} <= set(names)
        assert not {"purple_mark", "navy_mark"} & set(lift.env.segmentation_table.names)
        # visual only: the mark's geom collides with nothing
        model = place.env.sim.model
        gid = model.geom_name2id("purple_mark_g0")
        assert model.geom_contype[gid] == 0 and model.geom_conaffinity[gid] == 0
    finally:
        place.close()
        lift.close()


EXPERT_CASES = [
    ("stack_red_cube_green_cube", 3),
    ("stack_green_cube_yellow_cylinder", 4),
    ("place_red_cube_purple_mark", 5),
    ("place_yellow_cylinder_navy_mark", 6),
    ("topple_blue_cylinder", 7),
]


@pytest.mark.parametrize(("task", "seed"), EXPERT_CASES)
def test_expert_succeeds_and_success_is_false_at_reset(task: str, seed: int) -> None:
    pytest.importorskip("robosuite")
    from sir_pyg.envs.experts import run_expert_episode
    from sir_pyg.envs.make_env import make_env

    env = make_env(task, seed=0, render=False)
    try:
        env.reset(seed=seed, observe=False)
        assert not env.is_success()
        assert run_expert_episode(env, seed)
        assert env.is_success()
        # deterministic by seed, noise is accepted
        assert run_expert_episode(env, seed, noise=0.05)
    finally:
        env.close()


def test_marks_are_seen_and_named_in_both_fixed_views() -> None:
    pytest.importorskip("robosuite")
    import numpy as np

    from sir_pyg.envs.make_env import make_env

    env = make_env("place_red_cube_purple_mark", seed=0, image_size=96)
    try:
        obs = env.reset(seed=0)
        assert obs is not None and "purple_mark" in obs.relevant
        for frame in obs.cameras.values():
            seen = {obs.id_to_name[int(i)] for i in np.unique(frame.segmentation) if i}
            assert {"purple_mark", "navy_mark", "table"} <= seen
    finally:
        env.close()
