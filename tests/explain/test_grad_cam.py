"""Grad-CAM of the image baselines (``sir_pyg.policies.grad_cam``), its recording by
``PolicyAgent(grad_cam=True)`` and its reading back (``records``, ``grad_cam_metrics``).

Tiny policies on 64 × 64 images: the last ResNet18 stage is then 2 × 2, the smallest map
that Grad-CAM's weighting and the bilinear upsampling can tell apart from a constant.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from explain_factory import record_dict
from torch import Tensor
from torch_geometric.data import Batch, Data

from sir_pyg import constants as c
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.transforms.extract_instances import ExtractInstances
from sir_pyg.explain import GradCamView, RecordError, grad_cam_metrics, parse_record
from sir_pyg.policies import (
    DiffusionHeadSettings,
    GraphEncoderSettings,
    ImageEncoderSettings,
    PointCloudEncoderSettings,
    Policy,
    PolicyAgent,
    build_policy,
)
from sir_pyg.policies.grad_cam import GradCamShare, grad_cam, image_encoder_of, relevant_mass
from sir_pyg.training import AgentFactory

pytest.importorskip("captum")

SIZE = 64
CAMERAS = ("left", "right")
GOAL = 64  # the hashing text encoder's width
ACTION = 3


def tiny_policy(
    observation: str = "image", seed: int = 0, image: ImageEncoderSettings | None = None
) -> Policy:
    torch.manual_seed(seed)
    policy = build_policy(
        observation,
        "diffusion",
        node_dim=4,
        edge_dim=1,
        goal_dim=GOAL,
        action_dim=ACTION,
        proprio_dim=0,
        views=list(CAMERAS),
        chunk=10,
        token_dim=16,
        graph=GraphEncoderSettings(hidden_channels=16, scorer_hidden_channels=8),
        image=image or ImageEncoderSettings(out_channels=16),
        pointcloud=PointCloudEncoderSettings(
            out_channels=16, num_patches=4, patch_size=8, hidden_channels=16
        ),
        diffusion=DiffusionHeadSettings(width=16, encoder_layers=1, decoder_layers=1, heads=2),
        n_action_steps=6,
    )
    one = torch.ones(ACTION)
    policy.normalizer.set_stats(mean=0 * one, std=one, min=-one, max=one)
    return policy.eval()


def image_batch(seed: int = 0, points: bool = False) -> Batch:
    g = torch.Generator().manual_seed(seed)
    fields: dict[str, Tensor] = {
        c.IMAGE: torch.randint(0, 256, (1, len(CAMERAS), 3, SIZE, SIZE), generator=g).to(
            torch.uint8
        ),
        c.GOAL: torch.randn(1, GOAL, generator=g),
    }
    if points:
        fields["points"] = torch.randn(1, 64, 6, generator=g)
    return Batch.from_data_list([Data(**fields)])


def hand_grad_cam(policy: Policy, batch: Batch, seed: int) -> tuple[Tensor, Tensor]:
    """Grad-CAM by hand with a hook on the last stage: ``ReLU(Σ_k α_k A_k)`` and its
    bilinear upsampling (``align_corners=False``, :func:`F.interpolate`'s default)."""
    saved: list[Tensor] = []

    def keep(_module: Any, _inputs: Any, out: Tensor) -> None:
        out.retain_grad()
        saved.append(out)

    handle = image_encoder_of(policy).stages[-1].register_forward_hook(keep)
    try:
        cond, _ = policy.encode(batch, losses=False)
        a = policy.head.sample_with_grad(cond, torch.Generator().manual_seed(seed))
        executed = a[:, : policy.n_action_steps]
        (executed * executed.detach()).sum().backward()
    finally:
        handle.remove()
    (acts,) = saved
    assert acts.grad is not None
    alpha = acts.grad.mean(dim=(2, 3), keepdim=True)
    low = F.relu((alpha * acts).sum(1, keepdim=True))
    up = F.interpolate(low, (SIZE, SIZE), mode="bilinear", align_corners=False)
    policy.zero_grad(set_to_none=True)
    return low[:, 0].detach(), up[:, 0].detach()


# --- (a) shares ------------------------------------------------------------------------------


def test_shares_are_fractions_with_the_hand_made_extremes() -> None:
    policy = tiny_policy()
    out = grad_cam(policy, image_batch(), torch.Generator().manual_seed(0))
    maps = out.maps
    assert maps.shape == (2, SIZE, SIZE) and (maps >= 0).all() and maps.sum() > 0
    full = torch.ones(maps.shape, dtype=torch.bool)
    for share in relevant_mass(maps, full):
        assert share.share == pytest.approx(1.0) and share.relevant_area == 1.0
    for share in relevant_mass(maps, ~full):
        assert share.share == 0.0 and share.relevant_area == 0.0
    g = torch.Generator().manual_seed(1)
    mask = torch.rand(maps.shape, generator=g) < 0.3
    inside, outside = relevant_mass(maps, mask), relevant_mass(maps, ~mask)
    for a, b, m in zip(inside, outside, mask):
        assert a.share is not None and b.share is not None
        assert 0.0 <= a.share <= 1.0
        assert a.share + b.share == pytest.approx(1.0)  # the mass splits exactly
        assert a.relevant_area == pytest.approx(m.double().mean().item())


def test_a_uniform_map_gets_the_area_and_a_zero_map_no_share() -> None:
    mask = torch.zeros(2, 8, 8, dtype=torch.bool)
    mask[0, :2] = True  # a quarter of view 0
    maps = torch.stack([torch.full((8, 8), 3.0), torch.zeros(8, 8)])
    uniform, zero = relevant_mass(maps, mask)
    assert uniform == GradCamShare(share=0.25, relevant_area=0.25)
    assert zero == GradCamShare(share=None, relevant_area=0.0)  # recorded, not 0/0
    assert zero.to_json() == {c.REC_GRAD_CAM_SHARE: None, c.REC_GRAD_CAM_RELEVANT_AREA: 0.0}


def test_relevant_mass_refuses_bad_maps_and_masks() -> None:
    maps, mask = torch.ones(2, 4, 4), torch.ones(2, 4, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"must both be \[V, H, W\], got \(2, 4, 4\) and \(2, 4\)"):
        relevant_mass(maps, mask[..., 0])
    with pytest.raises(ValueError, match=r"`masks` must be bool, got torch\.float32"):
        relevant_mass(maps, mask.float())
    with pytest.raises(ValueError, match=r"finite and >= 0 \(ReLU'd"):
        relevant_mass(-maps, mask)
    with pytest.raises(ValueError, match=r"finite and >= 0"):
        relevant_mass(maps * math.nan, mask)


# --- (b) against Grad-CAM by hand ------------------------------------------------------------


@pytest.mark.parametrize("observation", ["image", "image_film", "image_pointcloud"])
def test_equals_grad_cam_computed_by_hand(observation: str) -> None:
    policy = tiny_policy(observation)
    batch = image_batch(points=observation == "image_pointcloud")
    out = grad_cam(policy, batch, torch.Generator().manual_seed(5))
    low, up = hand_grad_cam(policy, batch, seed=5)
    assert out.layer_maps.shape == (2, 2, 2) and low.sum() > 0  # not a trivial zero map
    torch.testing.assert_close(out.layer_maps, low, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(out.maps, up, rtol=1e-5, atol=1e-7)
    # The replay is the plan: the same noise gives the plan's normalised chunk.
    planned, _ = policy.plan(batch, torch.Generator().manual_seed(5))
    torch.testing.assert_close(out.actions, policy.normalizer.normalize(planned)[0])


@pytest.mark.parametrize("observation", ["image", "image_film"])
def test_crop_encoder_backbone_equals_grad_cam_computed_by_hand(
    observation: str, tmp_path: Any
) -> None:
    """The own pre-trained row (``backbone: crop_encoder``): the maps are on the last
    ResNet8 stage, 4 × 4 for 64 × 64 images."""
    from sir_pyg.encoders import ResNet8, save_encoder

    torch.manual_seed(0)
    path = save_encoder(ResNet8(embedding_dim=5, widths=(4, 8, 8)), tmp_path / "crop.pt")
    image = ImageEncoderSettings(out_channels=16, backbone="crop_encoder", pretrained=str(path))
    policy = tiny_policy(observation, image=image)
    encoder = image_encoder_of(policy)
    assert encoder.backbone_name == "crop_encoder" and len(encoder.stages) == 3
    batch = image_batch()
    out = grad_cam(policy, batch, torch.Generator().manual_seed(5))
    low, up = hand_grad_cam(policy, batch, seed=5)
    assert out.layer_maps.shape == (2, 4, 4) and low.sum() > 0
    torch.testing.assert_close(out.layer_maps, low, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(out.maps, up, rtol=1e-5, atol=1e-7)


# --- (c) determinism, and the agent's chunks unchanged ---------------------------------------


def test_same_generator_state_same_maps_and_the_generator_is_not_advanced() -> None:
    policy, batch = tiny_policy(), image_batch()
    g = torch.Generator().manual_seed(7)
    state = g.get_state()
    first = grad_cam(policy, batch, g)
    assert torch.equal(g.get_state(), state)
    second = grad_cam(policy, batch, torch.Generator().manual_seed(7))
    assert torch.equal(first.maps, second.maps) and torch.equal(first.actions, second.actions)
    other = grad_cam(policy, batch, torch.Generator().manual_seed(8))
    assert not torch.equal(first.actions, other.actions)  # the noise matters


def image_config() -> SceneGraphConfig:
    return SceneGraphConfig(representation="image", cameras=CAMERAS, min_pixels=4)


def test_agent_records_shares_and_executes_the_same_chunks() -> None:
    policy = tiny_policy()
    plain = PolicyAgent(policy, image_config(), "hashing", seed=3)
    cam = PolicyAgent(policy, image_config(), "hashing", seed=3, grad_cam=True)
    observations = [synthetic_observation(seed=s, size=SIZE, cameras=CAMERAS) for s in (0, 1)]
    plain.reset()
    cam.reset()
    for obs in observations:  # two plans: the generator's later states agree too
        a, views_a = plain.plan(obs)
        b, views_b = cam.plan(obs)
        assert np.array_equal(a, b) and views_a == views_b == {}
        assert plain.last_grad_cam is None
        summary = cam.last_grad_cam
        assert summary is not None and list(summary) == list(CAMERAS)
        # The relevant pixels are the relevant nodes' cleaned masks.
        nodes = ExtractInstances(list(CAMERAS), min_pixels=4)(obs)
        for name in CAMERAS:
            view = nodes[name]
            area = view.mask[view.relevant].any(0).double().mean().item()
            assert summary[name][c.REC_GRAD_CAM_RELEVANT_AREA] == pytest.approx(area, abs=1e-6)
            assert 0 < area < 1
            share = summary[name][c.REC_GRAD_CAM_SHARE]
            assert share is None or 0.0 <= share <= 1.0
    assert "grad_cam=True" in repr(cam)


def test_masks_of_is_the_union_of_the_named_nodes_masks() -> None:
    obs = synthetic_observation(seed=2, size=32, cameras=CAMERAS)
    extract = ExtractInstances(list(CAMERAS), min_pixels=4)
    nodes = extract(obs)
    for name, mask in extract.masks_of(obs, {"cube_0", "cube_1"}).items():
        view = nodes[name]
        chosen = torch.tensor([n in {"cube_0", "cube_1"} for n in view[c.NAMES]])
        assert np.array_equal(mask, view.mask[chosen].any(0).numpy())
    for mask in extract.masks_of(obs, {"not_in_the_scene"}).values():
        assert mask.shape == (32, 32) and not mask.any()


# --- (d) errors ------------------------------------------------------------------------------


def test_non_image_policies_and_bad_inputs_are_refused() -> None:
    graph = tiny_policy("graph")
    with pytest.raises(ValueError, match="this policy's encoder is GraphObservationEncoder"):
        grad_cam(graph, image_batch())
    with pytest.raises(ValueError, match="this policy's encoder is GraphObservationEncoder"):
        PolicyAgent(graph, SceneGraphConfig(cameras=CAMERAS), "hashing", grad_cam=True)
    with pytest.raises(ValueError, match="needs an image Policy, got Linear"):
        grad_cam(torch.nn.Linear(2, 2), image_batch())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"grad_cam needs an image policy; .* 'graph'"):
        AgentFactory({"scene_graph": {}, "observation": "graph"}, {}, grad_cam=True)
    policy = tiny_policy()
    two = Batch.from_data_list(image_batch().to_data_list() * 2)
    with pytest.raises(ValueError, match=r"one sample \[1, V, 3, H, W\], got \(2, 2, 3, 64, 64\)"):
        grad_cam(policy, two)
    with pytest.raises(ValueError, match="the policy is in training mode"):
        grad_cam(policy.train(), image_batch())


def test_an_image_agent_factory_with_grad_cam_pickles() -> None:
    import pickle

    factory = AgentFactory({"scene_graph": {}, "observation": "image_film"}, {}, grad_cam=True)
    assert pickle.loads(pickle.dumps(factory)).grad_cam is True


def plan_with(grad_cam_value: Any) -> dict[str, Any]:
    rec = record_dict()
    rec["plans"][0]["grad_cam"] = grad_cam_value
    return rec


@pytest.mark.parametrize(
    ("value", "key", "problem"),
    [
        ([0.5], "plans[0].grad_cam", "expected an object"),
        ({"left": 0.5}, "plans[0].grad_cam.left", "expected an object, got float"),
        ({"left": {"share": 0.5}}, "plans[0].grad_cam.left.relevant_area", "missing"),
        ({"left": {"relevant_area": 0.5}}, "plans[0].grad_cam.left.share", "missing"),
        (
            {"left": {"share": 1.5, "relevant_area": 0.1}},
            "plans[0].grad_cam.left.share",
            r"in \[0, 1\], got 1.5",
        ),
        (
            {"left": {"share": "high", "relevant_area": 0.1}},
            "plans[0].grad_cam.left.share",
            "expected a number, got str",
        ),
        (
            {"left": {"share": 0.5, "relevant_area": -0.1}},
            "plans[0].grad_cam.left.relevant_area",
            r"in \[0, 1\], got -0.1",
        ),
    ],
)
def test_malformed_grad_cam_fields_are_refused_naming_the_key(
    value: Any, key: str, problem: str
) -> None:
    with pytest.raises(RecordError, match=rf"^f.jsonl:3: key '{re.escape(key)}': .*{problem}"):
        parse_record(plan_with(value), where="f.jsonl:3")


# --- (e) records and metrics -----------------------------------------------------------------


def test_grad_cam_round_trips_through_the_record() -> None:
    value = {
        "right": {"share": None, "relevant_area": 0.0},
        "left": {"share": 0.75, "relevant_area": 0.125},
    }
    rec = parse_record(json.loads(json.dumps(plan_with(value))))
    assert rec.plans[0].grad_cam == {
        "left": GradCamView(share=0.75, relevant_area=0.125),
        "right": GradCamView(share=None, relevant_area=0.0),
    }
    assert rec.plans[1].grad_cam is None
    again = rec.to_json_dict()
    assert again["plans"][0]["grad_cam"] == value and "grad_cam" not in again["plans"][1]
    assert parse_record(json.loads(json.dumps(again))) == rec


def test_grad_cam_metrics_average_over_the_defined_maps() -> None:
    def image_record(episode: str, summaries: list[dict[str, Any] | None], **kw: Any) -> Any:
        plans = [{"step": 10 * i, "views": {}} for i in range(len(summaries))]
        for plan, summary in zip(plans, summaries):
            if summary is not None:
                plan["grad_cam"] = summary
        return parse_record(record_dict(episode_id=episode, model="image", plans=plans, **kw))

    both = {
        "left": {"share": 0.5, "relevant_area": 0.1},
        "right": {"share": None, "relevant_area": 0.3},
    }
    one = {"left": {"share": 0.9, "relevant_area": 0.2}}
    records = [
        image_record("a", [both, None, one]),
        image_record("b", [one]),
        image_record("c", [one], distractors=2),
        image_record("d", [None]),  # no summary: not counted
        parse_record(record_dict()),  # a graph policy's episode: not counted
    ]
    (zero, two) = grad_cam_metrics(records)
    assert (zero.model, zero.task, zero.distractors) == ("image", "lift_red_cube", 0)
    assert (zero.episodes, zero.plan_steps, zero.maps, zero.zero_maps) == (2, 3, 4, 1)
    assert zero.share == pytest.approx((0.5 + 0.9 + 0.9) / 3)
    assert zero.share_std == pytest.approx(float(np.std([0.5, 0.9, 0.9])))
    assert zero.relevant_area == pytest.approx((0.1 + 0.2 + 0.2) / 3)  # the same maps
    assert two.to_dict() == {
        "model": "image",
        "task": "lift_red_cube",
        "family": "lift",
        "distractors": 2,
        "episodes": 1,
        "plan_steps": 1,
        "maps": 1,
        "zero_maps": 0,
        "share": 0.9,
        "share_std": 0.0,
        "relevant_area": 0.2,
    }
    assert grad_cam_metrics([parse_record(record_dict())]) == []
