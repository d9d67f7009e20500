"""Task definitions (pure) and the scripted lift expert (physics only)."""

from __future__ import annotations

import pytest

from sir_pyg.envs.scene import SCENE_OBJECTS
from sir_pyg.envs.tasks import FAMILIES, TASKS, get_task, resolve_tasks


def test_every_object_has_a_lift_task_with_its_relevant_set() -> None:
    for obj in SCENE_OBJECTS:
        spec = TASKS[f"lift_{obj.name}"]
        assert spec.instruction == f"lift the {obj.name.replace('_', ' ')}"
        assert spec.relevant == {"robot", "gripper", obj.name}
        assert spec.family == "lift" and spec.objects == (obj.name,)
    assert get_task("lift_red_cube").instruction == "lift the red cube"


def test_unknown_task_names_the_choices() -> None:
    with pytest.raises(ValueError, match="choose from"):
        get_task("lift_purple_elephant")
    with pytest.raises(ValueError, match="1 object"):
        FAMILIES["lift"].task(("red_cube", "green_cube"))


@pytest.mark.parametrize(("task", "seed"), [("lift_red_cube", 0), ("lift_blue_cylinder", 1)])
def test_lift_expert_succeeds(task: str, seed: int) -> None:
    pytest.importorskip("robosuite")
    from sir_pyg.envs.experts import run_lift_episode
    from sir_pyg.envs.make_env import make_env

    env = make_env(task, seed=0, render=False)
    try:
        assert not env.reset(seed=seed, observe=False) and not env.is_success()
        assert run_lift_episode(env, seed=seed)
    finally:
        env.close()


def test_resolve_tasks_expands_families_and_all_in_order_without_repeats() -> None:
    lift = resolve_tasks("lift")
    assert lift == sorted(t for t in TASKS if t.startswith("lift_")) and len(lift) == 5
    assert resolve_tasks(["lift_red_cube", "lift"]) == ["lift_red_cube"] + [
        t for t in lift if t != "lift_red_cube"
    ]
    assert resolve_tasks(["topple", "all"])[:2] == [
        "topple_blue_cylinder",
        "topple_yellow_cylinder",
    ]
    assert sorted(resolve_tasks(["all", "stack"])) == sorted(TASKS)
    assert {get_task(t).family for t in resolve_tasks(list(FAMILIES))} == set(FAMILIES)


def test_resolve_tasks_errors_name_the_setting() -> None:
    with pytest.raises(
        ValueError, match=r"^rollout\.tasks: unknown task or family 'jump'; families"
    ):
        resolve_tasks(["lift", "jump"], what="rollout.tasks")
    with pytest.raises(
        ValueError, match=r"^tasks: give at least one task id, family name or 'all'"
    ):
        resolve_tasks([])
