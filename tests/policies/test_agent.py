"""PolicyAgent on the embedded suite: the same transform as training, sub-graphs of every
view, and one rollout through the runner with an AgentFactory (picklable)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from sir_pyg.data.datamodule import ActionStats
from sir_pyg.data.observation import Observation
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.policies.agent import PolicyAgent
from sir_pyg.training import AgentFactory, PolicyModule

pytest.importorskip("robosuite")

LABELS = (
    "robot",
    "gripper",
    "table",
    "red_cube",
    "green_cube",
    "blue_cylinder",
    "yellow_cylinder",
    "orange_ball",
    "other",
)


def module() -> PolicyModule:
    sg = SceneGraphConfig(modalities=("label", "box"), labels=LABELS, other_label="other")
    torch.manual_seed(0)
    m = PolicyModule(
        node_dim=sg.node_dim,
        edge_dim=sg.edge_dim,
        goal_dim=64,
        proprio_dim=9,
        scene_graph=sg,
        text_encoder="hashing",
        token_dim=32,
        graph={"variant": "sir", "hidden_channels": 32, "scorer_hidden_channels": 16},
        head_kwargs={"width": 32, "encoder_layers": 1, "decoder_layers": 1, "heads": 2},
    )
    stats = ActionStats(
        mean=torch.zeros(7), std=torch.ones(7), min=-torch.ones(7), max=torch.ones(7)
    )
    m.policy.normalizer.set_stats(**stats.to_dict())
    return m


def lift_observation() -> Observation:
    """One real 64 × 64 observation of the embedded suite (``lift_red_cube``, seed 3)."""
    from sir_pyg.envs.make_env import make_env

    env = make_env("lift_red_cube", seed=3, image_size=64)
    try:
        obs = env.reset()
    finally:
        env.close()
    assert obs is not None
    return obs


def test_plan_on_a_real_observation() -> None:
    obs = lift_observation()
    m = module()
    agent = PolicyAgent(m.policy, m.scene_graph, "hashing")  # type: ignore[arg-type]
    agent.reset()
    chunk, views = agent.plan(obs)
    assert chunk.shape == (10, 7) and np.isfinite(chunk).all()
    assert set(views) == {"agentview_left", "agentview_right"}
    for sg in views.values():
        # SIR keeps k = number of visible relevant nodes (which ones: the untrained scorer's
        # choice).
        assert sum(sg.kept) == len(set(sg.names) & obs.relevant)
        assert all(w == 0 for w, k in zip(sg.weight, sg.kept) if not k)
    agent.reset()
    again, _ = agent.plan(obs)
    np.testing.assert_array_equal(chunk, again)  # reset restarts the sampler's seed


def test_compiled_agent_compiles_the_sampler_and_the_graph_encoder() -> None:
    m = module()
    graph_encoders = set(m.policy.encoder.encoders.values())  # type: ignore[union-attr]
    assert not m.policy.head.compiled  # type: ignore[union-attr]
    assert not any(e.compiled for e in graph_encoders)
    agent = PolicyAgent(m.policy, m.scene_graph, "hashing", compile=True)  # type: ignore[arg-type]
    assert agent.compiled and m.policy.head.compiled  # type: ignore[union-attr]
    assert all(e.compiled for e in graph_encoders)
    assert "compiled=True" in repr(agent)
    # The BC head has no compiled sampler; its graph encoder is still compiled.
    bc = PolicyModule(**{**dict(m.hparams), "head": "bc_transformer", "head_kwargs": {}})
    assert bc.policy.compile_for_inference()
    assert all(e.compiled for e in bc.policy.encoder.encoders.values())  # type: ignore[union-attr]
    # A random-variant graph encoder and the BC head: nothing to compile, stays eager.
    graph = {**dict(m.hparams)["graph"], "variant": "random", "k": 2}
    rnd = PolicyModule(**{**dict(bc.hparams), "graph": graph})
    assert not rnd.policy.compile_for_inference()
    assert not PolicyAgent(rnd.policy, m.scene_graph, "hashing", compile=True).compiled  # type: ignore[arg-type]


def test_goal_size_mismatch_is_an_error() -> None:
    m = module()
    with pytest.raises(ValueError, match="gives 384-d goals, the policy expects 64"):
        PolicyAgent(m.policy, m.scene_graph, "minilm")  # type: ignore[arg-type]


def test_rollout_with_an_agent_factory(tmp_path: Path) -> None:
    from sir_pyg.eval.runner import run

    m = module()
    factory = m.agent_factory()
    assert isinstance(pickle.loads(pickle.dumps(factory)), AgentFactory)
    out = tmp_path / "rollouts.jsonl"
    results = run(
        factory,
        ["lift_red_cube"],
        1,
        seeds=[5],
        out=out,
        image_size=64,
        horizons={"lift": 20},
        progress=False,
        model=m.model_name,
    )
    (record,) = [json.loads(line) for line in out.read_text().splitlines()]
    assert record["model"] == "sir" and record["steps"] == 20 and not record["success"]
    assert record["failure"] is None
    assert [p["step"] for p in record["plans"]] == [0, 10]
    for plan in record["plans"]:
        for sg in plan["views"].values():
            assert sum(sg["kept"]) == len(set(sg["names"]) & set(record["relevant"]))
    assert results.success_rate() == 0.0


def test_policy_threads_apply_to_the_policy_only_and_are_restored() -> None:
    obs = lift_observation()
    m = module()
    plain = PolicyAgent(m.policy, m.scene_graph, "hashing")  # type: ignore[arg-type]
    want, _ = plain.plan(obs)
    agent = PolicyAgent(m.policy, m.scene_graph, "hashing", policy_threads=1)  # type: ignore[arg-type]
    assert "policy_threads=1" in repr(agent)
    seen: list[int] = []
    inner = m.policy.plan

    def spy(*args, **kwargs):  # type: ignore[no-untyped-def]
        seen.append(torch.get_num_threads())
        return inner(*args, **kwargs)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        m.policy.plan = spy  # type: ignore[method-assign]
        got, _ = agent.plan(obs)
        assert seen == [1] and torch.get_num_threads() == 2  # restored after the call
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)  # same seed, same chunk

        def fail(*args, **kwargs):  # type: ignore[no-untyped-def]
            raise RuntimeError("policy failed")

        m.policy.plan = fail  # type: ignore[method-assign]
        with pytest.raises(RuntimeError, match="policy failed"):
            agent.plan(obs)
        assert torch.get_num_threads() == 2  # restored on errors too
    finally:
        del m.policy.plan
        torch.set_num_threads(before)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "1"])
def test_bad_policy_threads_is_an_error(bad: object) -> None:
    m = module()
    with pytest.raises(ValueError, match="`policy_threads` must be None or an int >= 1"):
        PolicyAgent(m.policy, m.scene_graph, "hashing", policy_threads=bad)  # type: ignore[arg-type]
