"""Image baselines' input: the camera images of an observation as one dense field."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch_geometric.data import Data
from torch_geometric.transforms import BaseTransform

from sir_pyg import constants as c
from sir_pyg.data.observation import Observation, ObservationError, validate_observation


def select_cameras(obs: Observation, cameras: list[str] | None, where: str = "") -> list[str]:
    """``cameras`` (default: all, in the observation's order), each checked to be in ``obs``.

    Raises:
        ObservationError: naming the missing cameras and the ones the observation has.
    """
    chosen = list(cameras) if cameras is not None else list(obs.cameras)
    unknown = [cam for cam in chosen if cam not in obs.cameras]
    if unknown:
        raise ObservationError(
            f"{where + ': ' if where else ''}cameras {unknown} are not in the observation "
            f"(it has {list(obs.cameras)})"
        )
    return chosen


def _camera_list(cameras: Sequence[str] | None) -> list[str] | None:
    if cameras is None:
        return None
    if isinstance(cameras, str) or not cameras:
        raise ValueError(
            f"`cameras` must be a non-empty list of camera names or None, got {cameras!r}"
        )
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"`cameras` has duplicates: {list(cameras)}")
    return list(cameras)


class ImageObservation(BaseTransform):
    r"""An :class:`~sir_pyg.data.observation.Observation` → ``Data(image=[1, V, 3, H, W])``
    uint8, the cameras' RGB images (top row first) in the order of :obj:`cameras`, for
    :class:`~sir_pyg.policies.image_observation_encoder.ImageObservationEncoder`. A PyG
    ``Batch`` of these holds ``image [B, V, 3, H, W]``.

    The observation is checked with
    :func:`~sir_pyg.data.observation.validate_observation` (invalid depth allowed: the
    images do not use it) and never modified; the output owns its memory.

    Args:
        cameras (list[str], optional): Cameras to use, in token order (default: all, in the
            observation's order). All must have the same image size.
    """

    def __init__(self, cameras: list[str] | None = None) -> None:
        self.cameras = _camera_list(cameras)

    def forward(self, data: Observation, where: str = "") -> Data:
        obs = validate_observation(data, where, allow_invalid_depth=True)
        cameras = select_cameras(obs, self.cameras, where)
        sizes = {cam: obs.cameras[cam].image_size for cam in cameras}
        if len(set(sizes.values())) != 1:
            raise ObservationError(
                f"{where + ': ' if where else ''}the cameras' images differ in size {sizes}; "
                "ImageObservation stacks them and needs one size"
            )
        image = np.stack([obs.cameras[cam].rgb.transpose(2, 0, 1) for cam in cameras])
        return Data(**{c.IMAGE: torch.from_numpy(np.ascontiguousarray(image)).unsqueeze(0)})

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(cameras={self.cameras})"
