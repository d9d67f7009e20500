"""Task families and templated instructions for the tabletop suite.

A :class:`TaskFamily` (``lift``, ``stack``, ``place``) turns the names of the objects (and
marked regions) it acts on into a :class:`TaskSpec`: the task id (``"lift_red_cube"``), the
instruction (``"lift the red cube"``), the relevant instance names (robot, gripper and the
named objects and marks; they feed ``k`` and the L1 guidance of SIR) and a success check on
the simulator state. :data:`TASKS` holds every task of the default scene.

- ``lift X``: X's centre 4 cm above its resting height.
- ``stack X on Y``: X rests on Y's top (heights within 1.5 cm, centres within Y's half
  size in x/y), Y stands on the table and the gripper does not touch X.
- ``put X on the M mark``: X's centre lies inside the flat region M (visual only), X rests
  on the table and the gripper does not touch X. The scene of these tasks holds every mark
  of :data:`~sir_pyg.envs.scene.SCENE_MARKS` (the other mark stands as a distractor).
- ``knock over X`` (cylinders): X's axis tilts more than 60° from upright.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sir_pyg.envs.protocol import resolve_task_names
from sir_pyg.envs.scene import GRIPPER, ROBOT, SCENE_MARKS, SCENE_OBJECTS

if TYPE_CHECKING:
    from sir_pyg.envs.tabletop import TabletopEnv

#: Height (metres) an object's centre must rise above its resting height for "lift".
LIFT_HEIGHT = 0.04
#: Tolerance (metres) on "resting on": height error of the stacked object.
STACK_Z_TOL = 0.015
#: Height (metres) above the resting height below which a placed object counts as resting.
REST_Z_TOL = 0.01
#: Tilt (degrees) of a cylinder's axis from upright above which it counts as knocked over.
TOPPLE_TILT_DEG = 60.0


@dataclass(frozen=True)
class TaskSpec:
    """One instruction.

    Attributes:
        name: task id, e.g. ``"lift_red_cube"``.
        family: task family, e.g. ``"lift"``.
        instruction: the language instruction.
        objects: the instructed objects, in template order.
        relevant: robot, gripper, the instructed objects and marks.
        success: ``success(env) -> bool`` on the simulator state.
        targets: the instructed marked regions (after the objects in the template).
        scene_marks: the marks the task's scene holds (names in
            :data:`~sir_pyg.envs.scene.SCENE_MARKS`).
    """

    name: str
    family: str
    instruction: str
    objects: tuple[str, ...]
    relevant: frozenset[str]
    success: Callable[[TabletopEnv], bool]
    targets: tuple[str, ...] = ()
    scene_marks: tuple[str, ...] = ()


@dataclass(frozen=True)
class TaskFamily:
    """A template of tasks over ``arity`` objects.

    Attributes:
        name: family name (the task id's prefix).
        arity: how many objects an instruction names.
        template: ``str.format`` template over the objects' then the marks' phrases
            (``{0}``, ``{1}``).
        make_success: objects (then marks) → success check.
        n_marks: how many marked regions an instruction names (the scene then holds
            every mark of :data:`~sir_pyg.envs.scene.SCENE_MARKS`).
    """

    name: str
    arity: int
    template: str
    make_success: Callable[[tuple[str, ...]], Callable[[TabletopEnv], bool]]
    n_marks: int = 0

    def task(self, objects: Sequence[str], targets: Sequence[str] = ()) -> TaskSpec:
        """The :class:`TaskSpec` acting on ``objects`` (instance names) and ``targets``
        (mark names)."""
        objs, marks = tuple(objects), tuple(targets)
        if len(objs) != self.arity:
            raise ValueError(f"{self.name} takes {self.arity} object(s), got {list(objs)}")
        if len(marks) != self.n_marks:
            raise ValueError(f"{self.name} takes {self.n_marks} mark(s), got {list(marks)}")
        known = {m.name for m in SCENE_MARKS}
        if not set(marks) <= known:
            raise ValueError(f"unknown mark(s) {list(marks)}; choose from {sorted(known)}")
        words = (n.replace("_", " ") for n in (*objs, *marks))
        return TaskSpec(
            name="_".join((self.name, *objs, *marks)),
            family=self.name,
            instruction=self.template.format(*words),
            objects=objs,
            relevant=frozenset((ROBOT, GRIPPER, *objs, *marks)),
            success=self.make_success((*objs, *marks)),
            targets=marks,
            scene_marks=tuple(m.name for m in SCENE_MARKS) if self.n_marks else (),
        )


def _lift_success(objects: tuple[str, ...]) -> Callable[[TabletopEnv], bool]:
    (obj,) = objects

    def success(env: TabletopEnv) -> bool:
        rest = env.table_height + env.spec(obj).half_height
        return bool(env.object_pos(obj)[2] > rest + LIFT_HEIGHT)

    return success


def _stack_success(objects: tuple[str, ...]) -> Callable[[TabletopEnv], bool]:
    top, base = objects

    def success(env: TabletopEnv) -> bool:
        t, b = env.object_pos(top), env.object_pos(base)
        ts, bs = env.spec(top), env.spec(base)
        base_rest = env.table_height + bs.half_height
        want_z = b[2] + bs.half_height + ts.half_height
        return bool(
            abs(t[2] - want_z) < STACK_Z_TOL
            and np.all(np.abs(t[:2] - b[:2]) < bs.size[0])
            and abs(b[2] - base_rest) < REST_Z_TOL
            and not env.gripper_touches(top)
        )

    return success


def _place_success(objects: tuple[str, ...]) -> Callable[[TabletopEnv], bool]:
    obj, mark = objects

    def success(env: TabletopEnv) -> bool:
        p, c = env.object_pos(obj), env.mark_center(mark)
        rest = env.table_height + env.spec(obj).half_height
        return bool(
            np.all(np.abs(p[:2] - c[:2]) < env.mark(mark).half_size)
            and p[2] < rest + REST_Z_TOL
            and not env.gripper_touches(obj)
        )

    return success


def _topple_success(objects: tuple[str, ...]) -> Callable[[TabletopEnv], bool]:
    (obj,) = objects
    min_cos = float(np.cos(np.deg2rad(TOPPLE_TILT_DEG)))

    def success(env: TabletopEnv) -> bool:
        _, x, y, _ = env.object_quat(obj)
        axis_z = 1.0 - 2.0 * (x * x + y * y)  # world z of the body's z axis
        return bool(axis_z < min_cos)

    return success


LIFT = TaskFamily("lift", 1, "lift the {0}", _lift_success)
STACK = TaskFamily("stack", 2, "stack the {0} on the {1}", _stack_success)
PLACE = TaskFamily("place", 1, "put the {0} on the {1}", _place_success, n_marks=1)
TOPPLE = TaskFamily("topple", 1, "knock over the {0}", _topple_success)

#: Families by name.
FAMILIES: dict[str, TaskFamily] = {f.name: f for f in (LIFT, STACK, PLACE, TOPPLE)}

_CUBES = tuple(o.name for o in SCENE_OBJECTS if o.shape == "box")
_CYLINDERS = tuple(o.name for o in SCENE_OBJECTS if o.shape == "cylinder")
#: ``stack``: a cube on another cube or on a cylinder.
STACK_PAIRS: tuple[tuple[str, str], ...] = tuple(
    (top, base) for top in _CUBES for base in (*_CUBES, *_CYLINDERS) if base != top
)
#: ``place``: the objects that stay where they are put (balls roll off).
PLACE_OBJECTS: tuple[str, ...] = _CUBES + _CYLINDERS

#: Every task of the default scene by id.
TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in (
        *(LIFT.task((o.name,)) for o in SCENE_OBJECTS),
        *(STACK.task(pair) for pair in STACK_PAIRS),
        *(PLACE.task((o,), (m.name,)) for o in PLACE_OBJECTS for m in SCENE_MARKS),
        *(TOPPLE.task((o,)) for o in _CYLINDERS),
    )
}


def get_task(name: str) -> TaskSpec:
    """The task with id ``name``.

    Raises:
        ValueError: for an unknown id, listing the choices.
    """
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; choose from {sorted(TASKS)}") from None


def resolve_tasks(names: str | Iterable[str], what: str = "tasks") -> list[str]:
    """Task ids, in order and without repeats, from task ids, family names (``"lift"``:
    its tasks, sorted) and ``"all"`` (every task, sorted).

    Args:
        names: one name or several.
        what: the setting the names come from, for the error messages. (default: ``"tasks"``)

    Raises:
        ValueError: no name, or an unknown one (listing the families and tasks).
    """
    return resolve_task_names(TASKS, names, what)
