"""RolloutEvaluation: when it runs, what it logs, writes and prints (success with Wilson
intervals, beside the untrained baseline's), and how it splits across ranks."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

pytest.importorskip("robosuite")

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader, TensorDataset

from sir_pyg.constants import METRIC_ROLLOUT_SUCCESS, REC_EPISODE_ID, REC_MODEL, UNTRAINED_SUFFIX
from sir_pyg.eval.runner import read_jsonl
from sir_pyg.statistics import wilson_interval
from sir_pyg.training import rollout_callback
from sir_pyg.training.rollout_callback import RolloutEvaluation

sys.path.insert(0, str(Path(__file__).parents[1] / "eval"))  # test_runner_agents, episode_fakes
from test_runner_agents import ZeroAgent

TASK = "lift_red_cube"
KW: dict[str, Any] = {"image_size": 32, "horizons": {TASK: 60}, "progress": False}


class TinyModule(pl.LightningModule):
    """A linear regressor that provides agent_factory() (a zero-action agent)."""

    def __init__(self) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)
        self.factories = 0

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        x, y = batch
        return torch.nn.functional.mse_loss(self.layer(x), y)

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        x, y = batch
        self.log("val_loss", torch.nn.functional.mse_loss(self.layer(x), y))

    def test_step(self, batch: Any, batch_idx: int) -> None:
        self.validation_step(batch, batch_idx)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.1)

    def agent_factory(self) -> type[ZeroAgent]:
        self.factories += 1
        return ZeroAgent


def loader() -> DataLoader:
    g = torch.Generator().manual_seed(0)
    return DataLoader(
        TensorDataset(torch.randn(8, 2, generator=g), torch.randn(8, 1)), batch_size=4
    )


class LoggedValues(pl.Callback):
    """Records rollout/success after every validation epoch (what a checkpoint monitor sees)."""

    def __init__(self) -> None:
        self.values: list[float] = []

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not trainer.sanity_checking:
            self.values.append(float(trainer.callback_metrics[METRIC_ROLLOUT_SUCCESS]))


def test_fit_every_n_epochs_with_placeholders_and_test(tmp_path: Path) -> None:
    cb = RolloutEvaluation([TASK], episodes=2, every_n_epochs=2, out_dir=tmp_path / "ro", **KW)
    seen = LoggedValues()
    ckpt = pl.callbacks.ModelCheckpoint(
        dirpath=tmp_path / "ckpt", monitor=METRIC_ROLLOUT_SUCCESS, mode="max"
    )
    trainer = pl.Trainer(
        max_epochs=3,
        callbacks=[cb, seen, ckpt],
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=1,
        default_root_dir=tmp_path,
        accelerator="cpu",
    )
    module = TinyModule()
    trainer.fit(module, loader(), loader())
    # epochs 0, 1, 2: the rollout ran after epoch 1 only (not in the sanity check)
    assert module.factories == 1
    assert sorted(p.name for p in (tmp_path / "ro").iterdir()) == ["epoch_0001.jsonl"]
    records, _ = read_jsonl(tmp_path / "ro" / "epoch_0001.jsonl")
    assert [r["seed"] for r in records] == [0, 1] and {r["model"] for r in records} == {
        "TinyModule"
    }
    assert seen.values == [0.0, 0.0, 0.0]  # placeholder, result (zero actions fail), last value
    assert f"{METRIC_ROLLOUT_SUCCESS}/{TASK}" in trainer.callback_metrics
    assert ckpt.best_model_path  # the monitor found its metric every epoch
    trainer.test(module, loader(), verbose=False)
    assert module.factories == 2 and (tmp_path / "ro" / "test.jsonl").is_file()
    assert trainer.callback_metrics[METRIC_ROLLOUT_SUCCESS].item() == 0.0


def test_last_value_is_logged_on_skipped_epochs() -> None:
    cb = RolloutEvaluation([TASK], episodes=1, every_n_epochs=3, **KW)
    logged: list[tuple[str, float, bool]] = []
    module = SimpleNamespace(log=lambda n, v, sync_dist: logged.append((n, v, sync_dist)))
    trainer = SimpleNamespace(sanity_checking=False, current_epoch=0)
    cb.last = {METRIC_ROLLOUT_SUCCESS: 0.75, f"{METRIC_ROLLOUT_SUCCESS}/{TASK}": 0.5}
    cb.on_validation_epoch_end(trainer, module)  # type: ignore[arg-type]
    assert logged == [
        (METRIC_ROLLOUT_SUCCESS, 0.75, True),
        (f"{METRIC_ROLLOUT_SUCCESS}/{TASK}", 0.5, True),
    ]
    logged.clear()
    trainer.sanity_checking = True
    cb.on_validation_epoch_end(trainer, module)  # type: ignore[arg-type]
    assert logged == []
    fresh = RolloutEvaluation([TASK, "lift_green_cube"], episodes=1, distractors=[0, 2], **KW)
    assert fresh.last == {
        METRIC_ROLLOUT_SUCCESS: 0.0,
        f"{METRIC_ROLLOUT_SUCCESS}/{TASK}": 0.0,
        f"{METRIC_ROLLOUT_SUCCESS}/lift_green_cube": 0.0,
        f"{METRIC_ROLLOUT_SUCCESS}/distractors_0": 0.0,
        f"{METRIC_ROLLOUT_SUCCESS}/distractors_2": 0.0,
    }
    fresh.load_state_dict({"last": {METRIC_ROLLOUT_SUCCESS: 0.25}})
    assert fresh.last[METRIC_ROLLOUT_SUCCESS] == 0.25 and len(fresh.last) == 5


def test_ddp_splits_seeds_across_ranks_and_rank0_writes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two ranks simulated one after the other; the gather hands rank 0 both shares."""
    shares: dict[int, list[dict[str, Any]]] = {}

    def fake_gather(trainer: Any, obj: Any) -> list[Any]:
        shares[trainer.global_rank] = obj
        return [shares.get(r, []) for r in range(trainer.world_size)]

    monkeypatch.setattr(rollout_callback, "gather_objects", fake_gather)
    out = tmp_path / "ro"
    cb = {r: RolloutEvaluation([TASK], episodes=3, out_dir=out, model="m", **KW) for r in (1, 0)}
    for rank in (1, 0):
        trainer = SimpleNamespace(world_size=2, global_rank=rank)
        cb[rank].evaluate(trainer, TinyModule(), out / "epoch_0000.jsonl")  # type: ignore[arg-type]
    assert [r["seed"] for r in shares[0]] == [0, 2] and [r["seed"] for r in shares[1]] == [1]
    # only rank 0 writes the merged file, in seed order; each rank keeps a resumable shard
    merged, _ = read_jsonl(out / "epoch_0000.jsonl")
    assert [r["seed"] for r in merged] == [0, 1, 2]
    assert sorted(p.name for p in out.iterdir()) == [
        "epoch_0000.jsonl",
        "epoch_0000.jsonl.rank0",
        "epoch_0000.jsonl.rank1",
    ]
    assert [json.loads(x)[REC_EPISODE_ID] for x in (out / "epoch_0000.jsonl.rank1").open()] == [
        f"m|None|{TASK}|1|0"
    ]
    assert cb[0].last[METRIC_ROLLOUT_SUCCESS] == 0.0 and len(cb[0].last_results or []) == 3


def test_gather_without_distributed_and_bad_arguments() -> None:
    single = SimpleNamespace(world_size=1)
    assert rollout_callback.gather_objects(single, [1]) == [[1]]  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match=r"torch\.distributed is not initialised"):
        rollout_callback.gather_objects(SimpleNamespace(world_size=2), [])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="every_n_epochs must be an integer >= 1"):
        RolloutEvaluation([TASK], every_n_epochs=0)
    with pytest.raises(ValueError, match="seed 2000000 is outside"):
        RolloutEvaluation([TASK], episodes=1, seeds=[2_000_000])
    with pytest.raises(ValueError, match="unknown task or family 'nope'; families"):
        RolloutEvaluation(["nope"])
    cb = RolloutEvaluation([TASK], episodes=1, **KW)
    with pytest.raises(AttributeError, match="has no agent_factory"):
        cb.evaluate(SimpleNamespace(world_size=1, global_rank=0), object(), Path("x.jsonl"))  # type: ignore[arg-type]
    assert "RolloutEvaluation(tasks=['lift_red_cube']" in repr(cb)


def test_env_factory_is_used_for_tasks_and_episodes(tmp_path: Path) -> None:
    """The callback with another environment factory gives the records the runner gives
    with that factory (here the protocol's fake environment, which no simulator backs)."""
    from episode_fakes import ConstAgent, FakeEnvFactory

    from sir_pyg.eval.runner import run

    class ConstModule(TinyModule):
        def agent_factory(self) -> type[ConstAgent]:  # type: ignore[override]
            return ConstAgent

    factory = FakeEnvFactory()
    tasks = sorted(factory.tasks)[:2]
    cb = RolloutEvaluation(
        tasks, episodes=3, out_dir=tmp_path, progress=False, model="m", env_factory=factory
    )
    assert cb.tasks == tasks and set(cb.horizons) == set(tasks)
    trainer = SimpleNamespace(world_size=1, global_rank=0)
    got = cb.evaluate(trainer, ConstModule(), tmp_path / "e.jsonl")  # type: ignore[arg-type]
    want = run(ConstAgent, tasks, 3, env_factory=factory, progress=False, model="m")
    keys = ("episode_id", "task", "seed", "success", "steps", "failure")
    assert [[r[k] for k in keys] for r in got] == [[r[k] for k in keys] for r in want]
    assert {r["task"] for r in got} == set(tasks)
    with pytest.raises(ValueError, match=r"lift_red_cube"):
        RolloutEvaluation([TASK], env_factory=factory)  # not one of the fake's tasks


class _FakeSuite:
    """The protocol's fake environments (no simulator) and a module whose trained agent
    pushes (succeeds on some seeds) and whose untrained one does nothing (never does)."""

    @staticmethod
    def module(untrained: bool = True) -> TinyModule:
        from episode_fakes import ConstAgent

        class Module(TinyModule):
            def agent_factory(self) -> type[ConstAgent]:
                return ConstAgent

            def untrained_agent_factory(self) -> Any:
                if not untrained:
                    raise AssertionError("the untrained baseline ran again")
                return functools.partial(ConstAgent, 0.0)

        return Module()

    @staticmethod
    def callback(out: Path) -> RolloutEvaluation:
        from episode_fakes import FakeEnvFactory

        factory = FakeEnvFactory()
        return RolloutEvaluation(
            sorted(factory.tasks)[:2],
            episodes=4,
            distractors=[0, 1],
            out_dir=out,
            progress=False,
            model="m",
            env_factory=factory,
            compare_untrained=True,
            # the trained agent's push reaches seed s's goal at step 8 + s: 2 of the 4 seeds
            # succeed on push_block, 3 on push_far
            horizons={"push_block": 9, "push_far": 10},
        )


def test_untrained_records_carry_their_own_model_and_the_summary_has_intervals(
    tmp_path: Path,
) -> None:
    cb = _FakeSuite.callback(tmp_path)
    trainer = SimpleNamespace(world_size=1, global_rank=0)
    got = cb.evaluate(trainer, _FakeSuite.module(), tmp_path / "epoch_0000.jsonl")  # type: ignore[arg-type]
    base, _ = read_jsonl(tmp_path / rollout_callback.UNTRAINED_FILE)
    assert {r[REC_MODEL] for r in got} == {"m"}
    assert {r[REC_MODEL] for r in base} == {f"m{UNTRAINED_SUFFIX}"} == {"m_untrained"}
    assert [r[REC_EPISODE_ID] for r in base] == [
        r[REC_EPISODE_ID].replace("m|", "m_untrained|", 1) for r in got
    ]
    assert cb.untrained_results is not None and cb.untrained_results.records == base
    # every row: Wilson on the row's successes of its episodes
    k = sum(bool(r["success"]) for r in got)
    assert (k, len(got)) == (4 + 6, 16)  # 2 tasks x 2 distractor counts x 4 seeds
    trained, untrained = cb.intervals(got), cb.intervals(cb.untrained_results)
    assert trained[METRIC_ROLLOUT_SUCCESS] == wilson_interval(k, 16)
    assert untrained[METRIC_ROLLOUT_SUCCESS] == wilson_interval(0, 16)
    for task in cb.tasks:
        k_task = sum(bool(r["success"]) for r in got if r["task"] == task)
        assert trained[f"{METRIC_ROLLOUT_SUCCESS}/{task}"] == wilson_interval(k_task, 8)
    for d in (0, 1):
        k_d = sum(bool(r["success"]) for r in got if r["distractors"] == d)
        assert trained[f"{METRIC_ROLLOUT_SUCCESS}/distractors_{d}"] == wilson_interval(k_d, 8)
    text = cb.summary()
    assert text.splitlines()[:3] == [
        "rollout success, % [95 % Wilson interval] (n = episodes):",
        "| task | success | untrained |",
        "|---|---|---|",
    ]
    assert f"| all | {wilson_interval(k, 16).format()} | 0.0 [0.0, 19.4] (n=16) |" in text
    for task in cb.tasks:
        row = f"| {task} | {trained[f'{METRIC_ROLLOUT_SUCCESS}/{task}'].format()} |"
        assert f"{row} 0.0 [0.0, 32.4] (n=8) |" in text
    assert "| distractors_1 |" in text and "±" not in text

    # resumed: the untrained metrics come from the state dict and its records from the
    # file; the baseline does not run again
    again = _FakeSuite.callback(tmp_path)
    again.load_state_dict(cb.state_dict())
    assert again.untrained == cb.untrained and again.untrained_results is None
    again.evaluate(trainer, _FakeSuite.module(untrained=False), tmp_path / "epoch_0001.jsonl")  # type: ignore[arg-type]
    assert again.untrained_results is not None and len(again.untrained_results) == 16
    assert "| all |" in again.summary() and "0.0 [0.0, 19.4] (n=16) |" in again.summary()
    (tmp_path / rollout_callback.UNTRAINED_FILE).unlink()
    gone = _FakeSuite.callback(tmp_path)
    gone.load_state_dict(cb.state_dict())
    gone.last_results = cb.last_results
    assert f"| all | {wilson_interval(k, 16).format()} | 0.0 |" in gone.summary()


def test_after_fit_reports_trained_and_untrained_side_by_side(tmp_path: Path) -> None:
    from sir_pyg.cli import SirCLI

    out = tmp_path / "rollouts"
    cb = _FakeSuite.callback(out)
    trainer = SimpleNamespace(world_size=1, global_rank=0)
    cb.evaluate(trainer, _FakeSuite.module(), out / "epoch_0000.jsonl")  # type: ignore[arg-type]
    cb.evaluate(trainer, _FakeSuite.module(untrained=False), out / "epoch_0001.jsonl")  # type: ignore[arg-type]
    cli = SimpleNamespace(
        _stage_settings=lambda key: key == "report",
        trainer=SimpleNamespace(
            is_global_zero=True, default_root_dir=str(tmp_path), callbacks=[cb]
        ),
    )
    SirCLI.after_fit(cli)  # type: ignore[arg-type]
    tables = json.loads((tmp_path / "report" / "tables.json").read_text())
    assert [t["models"] for t in tables["tables"]] == [["m", "m_untrained"]] * 2
    overall = tables["tables"][0]["rows"][-1]["cells"]
    assert overall["m_untrained"]["successes"] == 0 and overall["m_untrained"]["episodes"] == 8
    assert overall["m"]["episodes"] == 8
    html = (tmp_path / "report" / "report.html").read_text()
    assert f"{tmp_path.name}: epoch_0001 + untrained" in html
    # an untrained file of the trained model's name (written before the baseline had its
    # own) would collide with the trained records: the report leaves it out
    lines = (out / rollout_callback.UNTRAINED_FILE).read_text().splitlines()
    old = [json.dumps({**json.loads(x), REC_MODEL: "m"}) for x in lines]
    (out / rollout_callback.UNTRAINED_FILE).write_text("\n".join(old) + "\n")
    SirCLI.after_fit(cli)  # type: ignore[arg-type]
    tables = json.loads((tmp_path / "report" / "tables.json").read_text())
    assert [t["models"] for t in tables["tables"]] == [["m"]] * 2
