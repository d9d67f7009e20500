"""Tests for :class:`sir_pyg.data.transforms.image_observation.ImageObservation`."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from sir_pyg import constants as c
from sir_pyg.data.observation import ObservationError
from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.transforms.image_observation import ImageObservation


def obs(**kw):
    return synthetic_observation(size=kw.pop("size", 24), cameras=("left", "right", "top"), **kw)


def test_images_in_camera_order():
    o = obs()
    out = ImageObservation(["top", "left"])(o)
    image = out[c.IMAGE]
    assert image.shape == (1, 2, 3, 24, 24) and image.dtype == torch.uint8
    for v, cam in enumerate(["top", "left"]):
        assert np.array_equal(image[0, v].permute(1, 2, 0).numpy(), o.cameras[cam].rgb)
    # default: all cameras, in the observation's order
    all_views = ImageObservation()(o)[c.IMAGE]
    assert all_views.shape[1] == 3
    assert torch.equal(all_views[0, 0], image[0, 1])  # "left" first
    assert repr(ImageObservation(["top"])) == "ImageObservation(cameras=['top'])"


def test_batches_to_b_v_3_h_w():
    t = ImageObservation(["left", "right"])
    batch = Batch.from_data_list([t(obs(seed=0)), t(obs(seed=1))])
    assert batch[c.IMAGE].shape == (2, 2, 3, 24, 24)
    assert not torch.equal(batch[c.IMAGE][0], batch[c.IMAGE][1])


def test_input_not_mutated_and_output_owns_memory():
    o = obs()
    before = copy.deepcopy(o)
    out = ImageObservation()(o)
    out[c.IMAGE].fill_(7)
    for cam, frame in o.cameras.items():
        assert np.array_equal(frame.rgb, before.cameras[cam].rgb), cam
        assert np.array_equal(frame.depth, before.cameras[cam].depth), cam


def test_bad_input():
    o = obs()
    with pytest.raises(ObservationError, match=r"cameras \['front'\] are not in the observation"):
        ImageObservation(["left", "front"])(o)
    bad_rgb = replace(o.cameras["left"], rgb=np.zeros((24, 24, 4), np.uint8))
    bad = replace(o, cameras={**o.cameras, "left": bad_rgb})
    with pytest.raises(ObservationError, match=r"camera 'left': `rgb` must be \[H, W, 3\]"):
        ImageObservation()(bad)
    small = synthetic_observation(size=16, cameras=("right",))
    mixed = replace(o, cameras={"left": o.cameras["left"], "right": small.cameras["right"]})
    with pytest.raises(ObservationError, match="differ in size"):
        ImageObservation()(mixed)
    with pytest.raises(ObservationError, match="expected an Observation"):
        ImageObservation()({"left": o.cameras["left"]})
    with pytest.raises(ValueError, match="duplicates"):
        ImageObservation(["left", "left"])
    with pytest.raises(ValueError, match="non-empty list of camera names"):
        ImageObservation("left")
