"""Policy: LeRobot API, no batch mutation, action queue, determinism, bad input."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from _tiny_policy import tiny_data, tiny_module
from torch_geometric.data import Batch

from sir_pyg import constants as c
from sir_pyg.policies.policy import reference_view


@pytest.fixture(scope="module")
def dm(tiny_demo_file: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    return tiny_data(tiny_demo_file, tmp_path_factory.mktemp("cache"))


@pytest.fixture
def batch(dm) -> dict[str, Batch]:  # type: ignore[no-untyped-def]
    return next(iter(dm.train_dataloader()))


def snapshot(batch: dict[str, Batch]) -> dict[str, dict[str, object]]:
    return {v: {k: copy.deepcopy(b[k]) for k in b.keys()} for v, b in batch.items()}  # noqa: SIM118


def test_forward_returns_loss_and_info_and_does_not_mutate(dm, batch) -> None:  # type: ignore[no-untyped-def]
    module = tiny_module(dm)
    before = snapshot(batch)
    loss, info = module.policy(batch)
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert {"loss/action", "loss/aux"} <= set(info)
    assert any(k.startswith("loss/histogram/") for k in info)
    assert any(k.startswith("loss/grounding/") for k in info)
    torch.testing.assert_close(loss.detach(), info["loss/action"] + info["loss/aux"])
    enc = info["encoding"]
    assert set(enc.node_masks) == set(dm.views)
    # SIR keeps k = number of relevant nodes per graph.
    for view, mask in enc.node_masks.items():
        torch.testing.assert_close(mask.k, batch[view][c.K].view(-1))
    after = snapshot(batch)
    for view in before:
        assert before[view].keys() == after[view].keys()
        for key, value in before[view].items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, after[view][key]), (view, key)
            else:
                assert value == after[view][key]


def test_gradients_reach_every_trained_part(dm, batch) -> None:  # type: ignore[no-untyped-def]
    module = tiny_module(dm)
    loss, _ = module.policy(batch)
    loss.backward()
    for name in ("goal_token", "proprio_token", "encoder", "head"):
        part = getattr(module.policy, name)
        grads = [p.grad for p in part.parameters() if p.requires_grad]
        assert grads and any(g is not None and g.abs().sum() > 0 for g in grads), name


def test_select_action_executes_the_chunk_open_loop(dm, batch) -> None:  # type: ignore[no-untyped-def]
    policy = tiny_module(dm).policy.eval()
    chunk = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(3))
    assert chunk.shape == (reference_view(batch).num_graphs, 10, 7)
    policy.reset()
    g = torch.Generator().manual_seed(3)
    actions = [policy.select_action(batch, generator=g) for _ in range(10)]
    torch.testing.assert_close(torch.stack(actions, dim=1), chunk)
    # The 11th call plans again; reset empties the queue.
    policy.select_action(batch, generator=g)
    assert len(policy._queue) == 9
    policy.reset()
    assert not policy._queue


def test_actions_are_unnormalised(dm, batch) -> None:  # type: ignore[no-untyped-def]
    policy = tiny_module(dm).policy.eval()
    stats = dm.action_stats
    chunk = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    z = policy.normalizer.normalize(chunk)
    torch.testing.assert_close(policy.normalizer.unnormalize(z), chunk, atol=1e-5, rtol=1e-5)
    assert chunk.abs().max() < (stats.max.abs().max() + stats.min.abs().max()) * 50


def test_same_seed_same_losses(dm, batch) -> None:  # type: ignore[no-untyped-def]
    losses = []
    for _ in range(2):
        torch.manual_seed(0)
        module = tiny_module(dm)
        torch.manual_seed(1)
        losses.append(module.policy(batch)[0])
    torch.testing.assert_close(losses[0], losses[1], rtol=0, atol=0)


def test_bad_input(dm, batch) -> None:  # type: ignore[no-untyped-def]
    policy = tiny_module(dm).policy
    first = next(iter(batch))
    bad = dict(batch)
    b = batch[first].clone()
    b[c.GOAL] = torch.zeros(b.num_graphs, 5)
    bad[first] = b
    with pytest.raises(ValueError, match=r"`goal` must be \[B, 64\]"):
        policy(bad)
    b = batch[first].clone()
    b[c.ACTION] = torch.zeros(b.num_graphs, 10, 6)
    with pytest.raises(ValueError, match=r"`action` must be \[B, 10, 7\]"):
        policy({**batch, first: b})
    b = batch[first].clone()
    del b[c.PROPRIO]
    with pytest.raises(ValueError, match="proprioception"):
        policy({**batch, first: b})
    with pytest.raises(KeyError, match="needs"):
        policy({first: batch[first]})
    with pytest.raises(ValueError, match="empty dict"):
        policy({})


def test_sir_without_relevant_is_an_error(dm, batch) -> None:  # type: ignore[no-untyped-def]
    policy = tiny_module(dm).policy
    stripped = {}
    for view, b in batch.items():
        b = b.clone()
        del b[c.RELEVANT]
        stripped[view] = b
    with pytest.raises(ValueError, match="variant 'sir' needs `relevant` and `k`"):
        policy(stripped)


def test_node_dim_mismatch_is_an_error(dm, batch) -> None:  # type: ignore[no-untyped-def]
    module = tiny_module(dm, node_dim=dm.node_dim + 1)
    with pytest.raises(ValueError, match="data and model configs disagree"):
        module.policy(batch)


def test_fusion_graph_policy(tiny_demo_file: Path, tmp_path: Path) -> None:
    dm = tiny_data(tiny_demo_file, tmp_path, views="fusion")
    assert dm.views == ["fusion"]
    module = tiny_module(dm)
    batch = next(iter(dm.train_dataloader()))
    assert isinstance(batch, Batch)
    loss, info = module.policy(batch)
    assert torch.isfinite(loss) and set(info["encoding"].node_masks) == {"fusion"}
