"""Task definitions (pure) and the scripted lift expert (physics only)."""

from __future__ import annotations

import pytest

from sir_pyg.envs.scene import SCENE_OBJECTS
from sir_pyg.envs.tasks import FAMILIES, TASKS, get_task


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
