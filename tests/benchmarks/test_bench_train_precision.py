"""The training-precision benchmark: a cell's fit arguments retargeted, the retrained
cell's episodes paired with the cell's, resumption, and its errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
TESTS = ROOT / "tests"
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(TESTS / "explain"))
sys.path.insert(0, str(TESTS / "training"))
import bench_train_precision as btp  # noqa: E402
from explain_factory import record_dict, write_jsonl  # noqa: E402
from test_configs import tiny_args  # noqa: E402

FLAG = "--data.init_args.scene_graph.encoder_precision"


def test_retrain_args_move_the_run_and_set_the_precision(tmp_path: Path) -> None:
    cell_args = ["-c", "conf/sir.yaml", "--trainer.default_root_dir", "cells/sir/seed0",
                 "--seed_everything", "1", FLAG, "bfloat16"]  # fmt: skip
    got = btp.retrain_args(cell_args, tmp_path / "run", "float32")
    assert got[:2] == ["-c", str(ROOT / "conf" / "sir.yaml")]
    assert Path(got[1]).is_file()
    assert got[got.index("--trainer.default_root_dir") + 1] == str(tmp_path / "run")
    assert got[got.index("--seed_everything") + 1] == "1"
    # the cell's own precision is replaced, not overridden by a later duplicate
    assert got.count(FLAG) == 1 and got[-2:] == [FLAG, "float32"]
    assert cell_args[3] == "cells/sir/seed0"  # the input is left alone
    with pytest.raises(ValueError, match=r"no --trainer\.default_root_dir VALUE"):
        btp.retrain_args(["-c", "conf/sir.yaml"], tmp_path, "float32")
    with pytest.raises(ValueError, match=r"no --trainer\.default_root_dir VALUE"):
        btp.retrain_args(["--trainer.default_root_dir"], tmp_path, "float32")
    with pytest.raises(ValueError, match=r"precision must be one of .*got 'float16'"):
        btp.retrain_args(cell_args, tmp_path, "float16")


def _fake_lightning(tmp_path: Path, body: str) -> list[str]:
    script = tmp_path / "fake_lightning.py"
    script.write_text(body)
    return [sys.executable, str(script)]


def test_fit_runs_once_and_reports_a_failure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = tmp_path / "calls.txt"
    ok = _fake_lightning(
        tmp_path, f"import sys\nopen({str(calls)!r}, 'a').write(' '.join(sys.argv[1:]) + '\\n')\n"
    )
    monkeypatch.setattr(btp, "lightning_command", lambda: ok)
    run = tmp_path / "run"
    assert btp.fit(["--x", "1"], tmp_path, run) > 0.0
    assert (run / "fit.done").is_file()
    assert calls.read_text() == "fit --x 1 --ckpt_path last\n"
    assert btp.fit(["--x", "1"], tmp_path, run) == 0.0  # done: not run again
    assert calls.read_text().count("\n") == 1

    bad = _fake_lightning(tmp_path, "import sys\nprint('bad config key')\nsys.exit(3)\n")
    monkeypatch.setattr(btp, "lightning_command", lambda: bad)
    with pytest.raises(RuntimeError, match=r"exited with 3:\n(.|\n)*bad config key"):
        btp.fit([], tmp_path, tmp_path / "other")
    assert not (tmp_path / "other" / "fit.done").exists()


def _rollouts(path: Path, wins: dict[tuple[str, int, int], bool]) -> Path:
    family = {"lift_red_cube": "lift", "stack_a_b": "stack"}
    return write_jsonl(
        path,
        [
            record_dict(
                episode_id=f"{t}|{s}|{d}",
                task=t,
                family=family[t],
                seed=s,
                distractors=d,
                success=ok,
            )
            for (t, s, d), ok in wins.items()
        ],
    )


def test_compare_pairs_zero_distractor_episodes_per_family(tmp_path: Path) -> None:
    cell = _rollouts(
        tmp_path / "cell.jsonl",
        {("lift_red_cube", 0, 0): True, ("lift_red_cube", 1, 0): False,
         ("stack_a_b", 0, 0): True, ("lift_red_cube", 0, 5): False},
    )  # fmt: skip
    retrained = {("lift_red_cube", 0, 0): True, ("lift_red_cube", 1, 0): True,
                 ("stack_a_b", 0, 0): False}  # fmt: skip
    family = {"lift_red_cube": "lift", "stack_a_b": "stack"}
    got = btp.compare(retrained, {"the cell": cell}, family, "float32")["the cell"]
    assert got["episodes"] == 3  # the distractor episode is not paired
    assert got["success"]["retrained"]["successes"] == 2
    assert got["success"]["reference"]["successes"] == 2
    assert got["per_family"] == {
        "lift": {"n": 2, "retrained": 2, "reference": 1},
        "stack": {"n": 1, "retrained": 0, "reference": 1},
    }
    assert got["flipped"] == [["lift_red_cube", 1, 0], ["stack_a_b", 0, 0]]
    assert got["paired_difference"]["estimate"] == pytest.approx(0.0)
    assert got["paired_difference_text"].startswith("trained in float32 − the cell")
    with pytest.raises(ValueError, match=r"no episode in both the trained in float32 \(1\)"):
        btp.compare({("other", 0, 0): True}, {"the cell": cell}, family, "float32")


def _cell(root: Path, fit_args: list[str], rollouts: bool = True) -> Path:
    cell = root / "cells" / "sir" / "seed0"
    (cell / "checkpoints").mkdir(parents=True)
    (cell / "checkpoints" / "last.ckpt").write_bytes(b"")
    spec = {"row": "sir", "seed": 0, "tasks": ["lift_red_cube"], "eval_seeds": [0, 1],
            "fit_args": fit_args, "horizons": {"lift": 5}}  # fmt: skip
    (cell / "spec.json").write_text(json.dumps(spec))
    if rollouts:
        _rollouts(
            cell / "rollouts.jsonl", {("lift_red_cube", 0, 0): True, ("lift_red_cube", 1, 0): True}
        )
    return cell


def test_main_fits_evaluates_and_writes_its_json(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cell = _cell(tmp_path / "suite", ["--trainer.default_root_dir", "cells/sir/seed0"])
    fits: list[tuple[list[str], Path, Path]] = []
    evaluations: list[dict[str, Any]] = []

    def fake_fit(args: list[str], root: Path, run_dir: Path) -> float:
        fits.append((args, root, run_dir))
        run_dir.mkdir(parents=True)
        return 12.0

    def fake_evaluate(checkpoint: Path, out: Path, **kwargs: Any) -> None:
        evaluations.append({"checkpoint": checkpoint, **kwargs})
        _rollouts(out, {("lift_red_cube", 0, 0): True, ("lift_red_cube", 1, 0): False})

    monkeypatch.setattr(btp, "fit", fake_fit)
    monkeypatch.setattr(btp, "evaluate_checkpoint", fake_evaluate)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out.json"
    monkeypatch.setattr(sys, "argv", ["x", str(cell), "--precision", "float32", "--out", str(out)])
    btp.main()
    ((args, root, run_dir),) = fits
    assert root == (tmp_path / "suite").resolve()
    assert run_dir == (tmp_path / "runs" / "train_precision" / "sir_seed0_float32").resolve()
    assert args[-2:] == [FLAG, "float32"]
    (ev,) = evaluations
    assert ev["checkpoint"] == run_dir / "checkpoints" / "last.ckpt"
    assert ev["scene_graph"] == {"encoder_precision": "float32"}
    assert ev["seeds"] == [0, 1] and ev["distractors"] == 0 and ev["horizons"] == {"lift": 5}
    payload = json.loads(out.read_text())
    assert payload["meta"]["wall_s"]["fit"] == 12.0
    c = payload["comparisons"]["the cell"]
    assert (c["success"]["retrained"]["successes"], c["success"]["reference"]["successes"]) == (
        1,
        2,
    )


def test_bad_input_names_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cell = _cell(tmp_path / "suite", ["--trainer.default_root_dir", "x"], rollouts=False)
    monkeypatch.setattr(sys, "argv", ["x", str(cell), "--precision", "float32"])
    with pytest.raises(FileNotFoundError, match=r"rollouts\.jsonl: no such rollouts file"):
        btp.main()
    monkeypatch.setattr(sys, "argv", ["x", str(cell), "--precision", "float16"])
    with pytest.raises(SystemExit):
        btp.main()
    monkeypatch.setattr(sys, "argv", ["x", str(cell), "--precision", "float32", "--workers", "0"])
    with pytest.raises(SystemExit):
        btp.main()


def test_a_tiny_cell_retrains_and_evaluates_end_to_end(
    tiny_demo_file: Path, tiny_crop_encoder: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "suite"
    fit_args = tiny_args(tiny_demo_file, tiny_crop_encoder, root / "cells" / "sir" / "seed0")[1:]
    fit_args += ["--trainer.fast_dev_run", "false", "--trainer.max_steps", "1",
                 "--trainer.limit_val_batches", "1"]  # fmt: skip
    cell = _cell(root, fit_args)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out.json"
    argv = ["x", str(cell), "--precision", "float32", "--workers", "1", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    btp.main()
    run_dir = tmp_path / "runs" / "train_precision" / "sir_seed0_float32"
    assert (run_dir / "checkpoints" / "last.ckpt").is_file() and (run_dir / "fit.done").is_file()
    payload = json.loads(out.read_text())
    assert payload["comparisons"]["the cell"]["episodes"] == 2
    # a second run finds the fit and the episodes done
    btp.main()
    assert json.loads(out.read_text())["meta"]["wall_s"]["fit"] == 0.0
