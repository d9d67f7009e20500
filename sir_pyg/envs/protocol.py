"""The environment protocol shared by the rollout runner and every simulator adapter.

A :class:`RolloutEnv` is one seeded task whose observations follow
:mod:`sir_pyg.data.observation`; an :class:`EnvFactory` makes one for an :class:`EnvSpec`
(task, distractors, horizon, cameras, image size) and describes the tasks it knows
(:class:`TaskInfo`). The tabletop suite (:class:`~sir_pyg.envs.make_env.TabletopTask`,
:class:`~sir_pyg.envs.make_env.TabletopEnvFactory`) and RoboCasa
(:class:`~sir_pyg.envs.robocasa.RoboCasaEnv`,
:class:`~sir_pyg.envs.robocasa.RoboCasaEnvFactory`) implement it; the runner
(:mod:`sir_pyg.eval`) uses nothing else of an environment.

>>> env = TabletopEnvFactory()(EnvSpec("lift_red_cube", horizon=200))    # doctest: +SKIP
>>> obs = env.reset(seed=0, observe=True)                                 # doctest: +SKIP
>>> result = env.step(action, observe=False)                              # doctest: +SKIP
>>> result.done, result.success, env.instability()                       # doctest: +SKIP

Both are :class:`typing.Protocol` classes (runtime-checkable), not abstract base classes:
an adapter wraps a third-party simulator (robosuite, RoboCasa) and should neither import
nor inherit from the runner's package to be evaluated by it, and a test double is any class
with the right members. What an ABC would check at instantiation,
:func:`conformance_errors` checks on a class or an instance (member names and parameter
lists, without calling a property); the runner applies it to every environment a factory
makes, so a mismatch fails with the members named instead of in the middle of an episode.

Instability: a simulator whose state went bad (NaN/inf positions, a solver that gave up)
keeps stepping without raising. :meth:`RolloutEnv.instability` is the check the episode loop
runs after every step, and the one it asks when a step raised; it returns an
:class:`EnvInstabilityError` whose :attr:`~EnvInstabilityError.failure` text
(``"<kind>: <message>"``, ``kind`` a class attribute: ``"instability"`` here,
``"mujoco_instability"`` for the MuJoCo-based envs) becomes the episode's ``failure``.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, Protocol, runtime_checkable

import numpy as np

from sir_pyg import constants as c
from sir_pyg.data.observation import Observation

__all__ = [
    "FAILURE_INSTABILITY",
    "EnvFactory",
    "EnvInstabilityError",
    "EnvSpec",
    "RolloutEnv",
    "StepResult",
    "TaskInfo",
    "conformance_errors",
    "resolve_task_names",
]

#: The failure kind of an :class:`EnvInstabilityError` (``"instability: <message>"``).
FAILURE_INSTABILITY = c.FAILURE_INSTABILITY


class EnvInstabilityError(RuntimeError):
    """The simulation went unstable: its state can no longer be trusted.

    Subclasses name their simulator in :attr:`kind` (the failure's prefix in the records).
    """

    #: The failure kind recorded before the message.
    kind: ClassVar[str] = FAILURE_INSTABILITY

    @property
    def failure(self) -> str:
        """The episode's failure text: ``"<kind>: <message>"``."""
        return f"{self.kind}: {self}"


class StepResult(NamedTuple):
    """The outcome of one control step.

    A tuple ``(observation, reward, done, info)``, so the gym-style unpacking
    ``obs, reward, done, info = env.step(a)`` keeps working.

    Attributes:
        observation: the observation after the step, or ``None`` when none was asked for.
        reward: the step's reward.
        done: the episode ended (success or the environment's own horizon).
        info: extra values; ``info["success"]`` is the task's success after the step.
    """

    observation: Observation | None
    reward: float
    done: bool
    info: dict[str, Any]

    @property
    def success(self) -> bool:
        """Whether the task's success condition held after the step (``info["success"]``).

        Raises:
            KeyError: ``info`` has no ``"success"`` (an environment breaking the protocol).
        """
        try:
            return bool(self.info["success"])
        except KeyError:
            raise KeyError(
                f"StepResult.info has no 'success' (keys {sorted(self.info)}): an environment "
                "implementing RolloutEnv must report it"
            ) from None


@runtime_checkable
class RolloutEnv(Protocol):
    """One seeded task: what the rollout runner's episode loop uses of an environment.

    Rendering is on request (``observe``): a policy that executes chunks of actions renders
    once per plan, not once per step.
    """

    @property
    def task(self) -> str:
        """The task id."""
        ...

    @property
    def instruction(self) -> str:
        """The current episode's language instruction."""
        ...

    @property
    def relevant(self) -> frozenset[str]:
        """Instance names relevant to the instruction in the current episode."""
        ...

    @property
    def action_dim(self) -> int:
        """The size of one action."""
        ...

    def reset(self, seed: int | None = None, observe: bool | None = None) -> Observation | None:
        """Start an episode; ``seed`` restarts its random stream (same seed, same scene).

        Returns the observation when ``observe`` (the default is the environment's), else
        ``None``. Resets the instability check.
        """
        ...

    def step(self, action: np.ndarray, observe: bool | None = None) -> StepResult:
        """Apply one action; the observation after it only when ``observe``."""
        ...

    def observation(self) -> Observation:
        """Render every camera at the current state."""
        ...

    def is_success(self) -> bool:
        """Whether the task's success condition holds now."""
        ...

    def instability(self, error: BaseException | None = None) -> EnvInstabilityError | None:
        """The instability since the last reset or check, else ``None``.

        Args:
            error: an exception :meth:`step` raised: the result says whether it was the
                simulator's instability (``None``: an ordinary error, the caller re-raises).
                (default: ``None``, check the current state)
        """
        ...

    def close(self) -> None:
        """Free the simulator (and its renderer)."""
        ...


@dataclass(frozen=True)
class EnvSpec:
    """What an environment is made for: the episodes of one task and distractor count.

    Attributes:
        task: task id.
        distractors: distractor objects in the scene. (default: ``0``)
        horizon: control steps per episode at most. (default: ``500``)
        cameras: cameras of each observation. (default: ``()``, the factory's)
        image_size: square image side. (default: ``128``)
    """

    task: str
    distractors: int = 0
    horizon: int = 500
    cameras: tuple[str, ...] = ()
    image_size: int = 128


@dataclass(frozen=True)
class TaskInfo:
    """A task's description as the rollout records carry it (before any episode runs).

    Attributes:
        name: task id.
        family: the group it belongs to (``"lift"``; RoboCasa: ``"pnp"``, ``"doors"``, …).
        instruction: its language instruction; ``""`` where each episode words its own
            (then the record takes the episode's, :attr:`RolloutEnv.instruction`).
        relevant: instance names relevant to the instruction.
        horizon: default control steps per episode.
    """

    name: str
    family: str
    instruction: str
    relevant: frozenset[str]
    horizon: int


@runtime_checkable
class EnvFactory(Protocol):
    """Makes the environment of an :class:`EnvSpec` and describes the tasks it knows.

    Implementations must be picklable (spawned rollout workers unpickle them) and hashable,
    compared by value (frozen dataclasses are both): in-process runs keep their open
    environments per factory between :func:`sir_pyg.eval.run` calls.
    """

    @property
    def tasks(self) -> Mapping[str, TaskInfo]:
        """Every task id this factory makes, with its description."""
        ...

    @property
    def default_cameras(self) -> tuple[str, ...]:
        """The cameras an :class:`EnvSpec` without cameras gets."""
        ...

    @property
    def max_distractors(self) -> int:
        """The largest distractor count an :class:`EnvSpec` may ask for."""
        ...

    def resolve_tasks(self, names: str | Sequence[str], what: str = "tasks") -> list[str]:
        """Task ids, in order and without repeats, from ids, family names and ``"all"``.

        Raises:
            ValueError: no name, or an unknown one (the message names ``what``).
        """
        ...

    def distractor_names(self, count: int) -> list[str]:
        """The instance names of the first ``count`` distractors.

        Raises:
            ValueError: ``count`` outside ``0..max_distractors``.
        """
        ...

    def prepare(self) -> None:
        """Process-wide set-up, run once per process before the agent is made (the agent
        may import the simulator, which can fix settings such as the GL backend)."""
        ...

    def __call__(self, spec: EnvSpec) -> RolloutEnv:
        """A new environment for ``spec``."""
        ...


class _HasFamily(Protocol):
    @property
    def family(self) -> str: ...


def resolve_task_names(
    catalog: Mapping[str, _HasFamily], names: str | Iterable[str], what: str = "tasks"
) -> list[str]:
    """Task ids of ``catalog`` from ids, family names (their tasks, sorted) and ``"all"``.

    Args:
        catalog: task id → description (an :attr:`EnvFactory.tasks`).
        names: one name or several.
        what: the setting the names come from, for the error messages. (default: ``"tasks"``)

    Raises:
        ValueError: no name, or an unknown one (listing the families and tasks).
    """
    items = [names] if isinstance(names, str) else list(names)
    if not items:
        raise ValueError(f"{what}: give at least one task id, family name or 'all'")
    families = sorted({info.family for info in catalog.values()})
    out: list[str] = []
    for name in items:
        if name == "all":
            ids = sorted(catalog)
        elif name in families:
            ids = sorted(t for t, info in catalog.items() if info.family == name)
        elif name in catalog:
            ids = [name]
        else:
            raise ValueError(
                f"{what}: unknown task or family {name!r}; families: {families}, "
                f"tasks: {sorted(catalog)}"
            )
        out.extend(t for t in ids if t not in out)
    return out


def _protocol_members(protocol: type) -> list[str]:
    names = dict.fromkeys(getattr(protocol, "__annotations__", {}))
    for name, value in vars(protocol).items():
        public = not name.startswith("_") or name == "__call__"
        if public and (callable(value) or isinstance(value, property)):
            names[name] = None
    return list(names)


def _signature(member: Any) -> inspect.Signature | None:
    """The call signature of a class member without ``self`` (``None``: not a method)."""
    if isinstance(member, staticmethod):
        return inspect.signature(member.__func__)
    if isinstance(member, classmethod) or inspect.isfunction(member):
        func = member.__func__ if isinstance(member, classmethod) else member
        params = list(inspect.signature(func).parameters.values())[1:]
        return inspect.Signature(params)
    return None


def _signature_errors(name: str, want: inspect.Signature, have: inspect.Signature) -> list[str]:
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    has_params = have.parameters
    if any(p.kind is inspect.Parameter.VAR_POSITIONAL for p in has_params.values()) and any(
        p.kind is inspect.Parameter.VAR_KEYWORD for p in has_params.values()
    ):
        return []  # (*args, **kwargs) takes anything
    errors = []
    want_pos = [p.name for p in want.parameters.values() if p.kind in kinds]
    have_pos = [p.name for p in has_params.values() if p.kind in kinds]
    if have_pos[: len(want_pos)] != want_pos:
        errors.append(f"{name}(): positional parameters {have_pos}, expected {want_pos} first")
    for p in want.parameters.values():
        q = has_params.get(p.name)
        if q is None:
            errors.append(f"{name}(): no parameter {p.name!r}")
        elif p.default is not inspect.Parameter.empty and q.default is inspect.Parameter.empty:
            errors.append(f"{name}(): parameter {p.name!r} needs a default")
    for q in has_params.values():
        extra = q.name not in want.parameters and q.kind not in (
            inspect.Parameter.VAR_POSITIONAL,
            inspect.Parameter.VAR_KEYWORD,
        )
        if extra and q.default is inspect.Parameter.empty:
            errors.append(f"{name}(): extra parameter {q.name!r} has no default")
    return errors


def conformance_errors(obj: object, protocol: type = RolloutEnv) -> list[str]:
    """What ``obj`` (a class or an instance) lacks to implement ``protocol``.

    Checks that every member exists (a property, method or attribute; on a class, an
    annotated attribute counts) and that every method takes the protocol's parameters,
    positional ones in the same order, with defaults where the protocol has them; extra
    parameters need defaults. No property is evaluated.

    Args:
        obj: the class or instance to check.
        protocol: :class:`RolloutEnv` or :class:`EnvFactory`. (default: :class:`RolloutEnv`)

    Returns:
        One message per problem; empty when ``obj`` conforms.
    """
    cls = obj if isinstance(obj, type) else type(obj)
    annotated = {n for k in cls.__mro__ for n in getattr(k, "__annotations__", {})}
    errors = []
    for name in _protocol_members(protocol):
        want_member = inspect.getattr_static(protocol, name)
        try:
            have_member = inspect.getattr_static(obj, name)
        except AttributeError:
            if name not in annotated:
                errors.append(f"no member {name!r}")
            continue
        want = _signature(want_member)
        if want is None:
            continue
        own = not isinstance(obj, type) and name in getattr(obj, "__dict__", {})
        if own and callable(have_member):  # an instance's own callable: no self to drop
            have: inspect.Signature | None = inspect.signature(have_member)
        else:
            have = _signature(have_member)
        if have is None:
            errors.append(f"{name} must be a method, got {type(have_member).__name__}")
            continue
        errors.extend(_signature_errors(name, want, have))
    return errors
