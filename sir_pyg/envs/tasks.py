"""Task families and templated instructions for the tabletop suite.

A :class:`TaskFamily` (``lift``; later ``stack``, ``push``, ``place_in_bin``) turns the
names of the objects it acts on into a :class:`TaskSpec`: the task id (``"lift_red_cube"``),
the instruction (``"lift the red cube"``), the relevant instance names (robot, gripper and
the named objects; they feed ``k`` and the L1 guidance of SIR) and a success check on the
simulator state. :data:`TASKS` holds every task of the default scene.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sir_pyg.envs.scene import GRIPPER, ROBOT, SCENE_OBJECTS

if TYPE_CHECKING:
    from sir_pyg.envs.tabletop import TabletopEnv

#: Height (metres) an object's centre must rise above its resting height for "lift".
LIFT_HEIGHT = 0.04


@dataclass(frozen=True)
class TaskSpec:
    """One instruction.

    Attributes:
        name: task id, e.g. ``"lift_red_cube"``.
        family: task family, e.g. ``"lift"``.
        instruction: the language instruction.
        objects: the instructed objects, in template order.
        relevant: robot, gripper and the instructed objects.
        success: ``success(env) -> bool`` on the simulator state.
    """

    name: str
    family: str
    instruction: str
    objects: tuple[str, ...]
    relevant: frozenset[str]
    success: Callable[[TabletopEnv], bool]


@dataclass(frozen=True)
class TaskFamily:
    """A template of tasks over ``arity`` objects.

    Attributes:
        name: family name (the task id's prefix).
        arity: how many objects an instruction names.
        template: ``str.format`` template over the objects' phrases (``{0}``, ``{1}``).
        make_success: objects → success check.
    """

    name: str
    arity: int
    template: str
    make_success: Callable[[tuple[str, ...]], Callable[[TabletopEnv], bool]]

    def task(self, objects: Sequence[str]) -> TaskSpec:
        """The :class:`TaskSpec` acting on ``objects`` (instance names)."""
        objs = tuple(objects)
        if len(objs) != self.arity:
            raise ValueError(f"{self.name} takes {self.arity} object(s), got {list(objs)}")
        return TaskSpec(
            name="_".join((self.name, *objs)),
            family=self.name,
            instruction=self.template.format(*(o.replace("_", " ") for o in objs)),
            objects=objs,
            relevant=frozenset((ROBOT, GRIPPER, *objs)),
            success=self.make_success(objs),
        )


def _lift_success(objects: tuple[str, ...]) -> Callable[[TabletopEnv], bool]:
    (obj,) = objects

    def success(env: TabletopEnv) -> bool:
        rest = env.table_height + env.spec(obj).half_height
        return bool(env.object_pos(obj)[2] > rest + LIFT_HEIGHT)

    return success


LIFT = TaskFamily("lift", 1, "lift the {0}", _lift_success)

#: Families by name.
FAMILIES: dict[str, TaskFamily] = {f.name: f for f in (LIFT,)}

#: Every task of the default scene by id.
TASKS: dict[str, TaskSpec] = {t.name: t for t in (LIFT.task((o.name,)) for o in SCENE_OBJECTS)}


def get_task(name: str) -> TaskSpec:
    """The task with id ``name``.

    Raises:
        ValueError: for an unknown id, listing the choices.
    """
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; choose from {sorted(TASKS)}") from None
