"""The tabletop scene's vocabulary: objects, distractors, cameras and node names.

Pure Python (no robosuite import), so task definitions and tests of names need no simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

#: Instance names of the non-object nodes.
ROBOT, GRIPPER, TABLE, FLOOR = "robot", "gripper", "table", "floor"

#: The two fixed views: name → (position, look-at target), world frame, metres.
FIXED_CAMERAS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "agentview_left": ((0.4, 0.45, 1.25), (-0.1, 0.0, 0.85)),
    "agentview_right": ((0.4, -0.45, 1.25), (-0.1, 0.0, 0.85)),
}
#: The wrist camera robosuite's Panda carries.
EYE_IN_HAND = "robot0_eye_in_hand"
CAMERA_FOVY = 50.0


@dataclass(frozen=True)
class ObjectSpec:
    """One primitive object.

    Attributes:
        name: instance name, e.g. ``"red_cube"`` (also the MuJoCo name prefix).
        shape: ``"box"``, ``"cylinder"`` or ``"ball"``.
        rgba: colour.
        size: robosuite's size: box half-extents ``(x, y, z)``, cylinder ``(radius,
            half-height)``, ball ``(radius,)``.
    """

    name: str
    shape: str
    rgba: tuple[float, float, float, float]
    size: tuple[float, ...]

    @property
    def half_height(self) -> float:
        """Height of the centre above the table when resting."""
        return float(self.size[-1] if self.shape != "ball" else self.size[0])

    @property
    def phrase(self) -> str:
        """The name as words: ``"red_cube"`` → ``"red cube"``."""
        return self.name.replace("_", " ")

    @property
    def horizontal_radius(self) -> float:
        """Radius of the object's footprint on the table (any yaw), as robosuite's
        ``MujocoObject.horizontal_radius``: a box's half diagonal, else the radius."""
        if self.shape == "box":
            return float((self.size[0] ** 2 + self.size[1] ** 2) ** 0.5)
        return float(self.size[0])

    def build(self) -> Any:
        """The robosuite ``MujocoObject`` (fixed size: the model is the same every episode)."""
        from robosuite.models.objects import BallObject, BoxObject, CylinderObject

        size = list(self.size)
        rgba = list(self.rgba)
        if self.shape == "box":
            return BoxObject(name=self.name, size=size, rgba=rgba)
        if self.shape == "cylinder":
            return CylinderObject(name=self.name, size=size, rgba=rgba, friction=(1.0, 0.005, 1e-4))
        if self.shape == "ball":
            return BallObject(name=self.name, size=size, rgba=rgba)
        raise ValueError(f"unknown shape {self.shape!r}; choose from box, cylinder, ball")


#: The scene every task uses (training objects).
SCENE_OBJECTS: tuple[ObjectSpec, ...] = (
    ObjectSpec("red_cube", "box", (0.85, 0.1, 0.1, 1.0), (0.02, 0.02, 0.02)),
    ObjectSpec("green_cube", "box", (0.1, 0.7, 0.2, 1.0), (0.02, 0.02, 0.02)),
    ObjectSpec("blue_cylinder", "cylinder", (0.1, 0.25, 0.85, 1.0), (0.02, 0.03)),
    ObjectSpec("yellow_cylinder", "cylinder", (0.9, 0.8, 0.1, 1.0), (0.02, 0.03)),
    ObjectSpec("orange_ball", "ball", (0.95, 0.5, 0.05, 1.0), (0.022,)),
)

#: Distractors: shape/colour combinations never used by :data:`SCENE_OBJECTS`.
DISTRACTOR_OBJECTS: tuple[ObjectSpec, ...] = (
    ObjectSpec("cyan_ball", "ball", (0.1, 0.85, 0.85, 1.0), (0.02,)),
    ObjectSpec("magenta_cylinder", "cylinder", (0.85, 0.1, 0.75, 1.0), (0.018, 0.025)),
    ObjectSpec("white_cube", "box", (0.95, 0.95, 0.95, 1.0), (0.018, 0.018, 0.018)),
    ObjectSpec("gray_ball", "ball", (0.5, 0.5, 0.5, 1.0), (0.02,)),
    ObjectSpec("pink_cube", "box", (1.0, 0.6, 0.7, 1.0), (0.018, 0.018, 0.018)),
    ObjectSpec("brown_cylinder", "cylinder", (0.45, 0.3, 0.15, 1.0), (0.018, 0.025)),
    ObjectSpec("black_cube", "box", (0.08, 0.08, 0.08, 1.0), (0.018, 0.018, 0.018)),
    ObjectSpec("teal_ball", "ball", (0.0, 0.5, 0.5, 1.0), (0.02,)),
    ObjectSpec("lime_cylinder", "cylinder", (0.6, 0.95, 0.2, 1.0), (0.018, 0.025)),
)


@dataclass(frozen=True)
class MarkSpec:
    """A flat, visual-only target region on the table (no collision; a node of its own).

    Attributes:
        name: instance name, e.g. ``"purple_mark"`` (also the MuJoCo body name).
        rgba: colour.
        center: ``(x, y)`` of the centre relative to the table centre, metres.
        half_size: half side of the square region, metres.
    """

    name: str
    rgba: tuple[float, float, float, float]
    center: tuple[float, float]
    half_size: float = 0.05

    @property
    def phrase(self) -> str:
        """The name as words: ``"purple_mark"`` → ``"purple mark"``."""
        return self.name.replace("_", " ")


#: Marked regions beside the objects' placement region (``y`` beyond ±0.22 m), present in
#: the scenes of the tasks that name a mark.
SCENE_MARKS: tuple[MarkSpec, ...] = (
    MarkSpec("purple_mark", (0.55, 0.2, 0.75, 1.0), (0.0, 0.30)),
    MarkSpec("navy_mark", (0.1, 0.1, 0.45, 1.0), (0.0, -0.30)),
)


#: Half extents ``(x, y)`` (metres, around the table centre) of the region distractors are
#: placed in: the objects' region (``±0.16 × ±0.22``) widened to the marks' rows, all of it
#: in view of at least one fixed camera.
DISTRACTOR_RANGE: tuple[float, float] = (0.18, 0.34)
#: Minimum gap (metres) between a distractor's footprint and any other object's footprint
#: or any mark.
DISTRACTOR_GAP = 0.01
#: Minimum gap (metres) between a distractor's footprint and the footprint of an instructed
#: object or an instructed mark: room for the open fingers (±4.5 cm from the grasp centre)
#: and for a toppled cylinder.
DISTRACTOR_CLEARANCE = 0.05
