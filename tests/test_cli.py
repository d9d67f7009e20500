"""The command line's refusals (``sir_pyg.cli``): a bad setting is one stderr line
``lightning: error: <key>: <detail>`` naming the key and the value, exit status 2, and is
refused before any data work; ``--debug``/``SIR_DEBUG=1`` give the full traceback."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from sir_pyg.cli import ConfigError, describe_constructor_error, describe_parse_error, main
from sir_pyg.data.datamodule import DemoDataModule

ROOT = Path(__file__).resolve().parents[1]
SIR = str(ROOT / "conf" / "sir.yaml")

#: (extra arguments, key named, texts the line holds: the value and what is allowed).
REFUSED = {
    "unknown variant": (
        ["--model.init_args.graph.variant", "bogus"],
        "model.init_args.graph.variant",
        ["'bogus'", "'sir'", "'topk'"],
    ),
    "misspelt key": (
        ["--data.init_args.batch_sise", "4"],
        "data.init_args.batch_sise",
        ["did you mean 'batch_size'?"],
    ),
    "not an int": (
        ["--data.init_args.batch_size", "abc"],
        "data.init_args.batch_size",
        ["expected an int", "'abc'"],
    ),
    "val_fraction out of range": (
        ["--data.init_args.val_fraction", "1.5"],
        "data.init_args.val_fraction",
        ["(0, 1)", "1.5"],
    ),
    "misspelt graph setting": (
        ["--model.init_args.graph.variantt", "sir"],
        "model.init_args.graph.variantt",
        ["did you mean 'variant'?"],
    ),
    "misspelt trainer key": (
        ["--trainer.max_epochz", "3"],
        "trainer.max_epochz",
        ["'trainer.max_epochs'"],
    ),
    "misspelt dataclass key": (
        ["--data.init_args.scene_graph.modalitiez", "[box]"],
        "data.init_args.scene_graph.modalitiez",
        ["'modalities'"],
    ),
    "nested dataclass value": (
        ["--data.init_args.scene_graph.views", "bogus"],
        "data.init_args.scene_graph.views",
        ["'split'", "'fusion'", "'bogus'"],
    ),
    "unknown text encoder": (
        ["--data.init_args.text_encoder", "bogus"],
        "data.init_args.text_encoder",
        ["'minilm'", "'bogus'"],
    ),
    "unknown collection task": (
        ["--collect.tasks", "[lift_purple_elephant]"],
        "collect.tasks",
        ["'lift_purple_elephant'", "'lift'"],
    ),
    "negative loader workers": (
        ["--data.init_args.num_workers", "-1"],
        "data.init_args.num_workers",
        [">= 0", "-1"],
    ),
    "unknown pre-training encoder": (
        ["--pretrain.crop_encoder", "vgg"],
        "pretrain.crop_encoder",
        ["'resnet8'", "'vgg'"],
    ),
    "trainer setting": (
        ["--trainer.accelerator", "bogus"],
        "trainer.accelerator",
        ["'bogus'", "cpu"],
    ),
    "unknown model class": (
        ["--model", "sir_pyg.training.NoSuchModule"],
        "model",
        ["cannot import 'sir_pyg.training.NoSuchModule'"],
    ),
}


@pytest.fixture(autouse=True)
def plain_argv(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No pytest arguments in sys.argv (LightningCLI warns), no debug setting, and a
    working directory of its own (the config's relative paths land there)."""
    monkeypatch.setattr(sys, "argv", ["lightning"])
    monkeypatch.delenv("SIR_DEBUG", raising=False)
    monkeypatch.chdir(tmp_path)


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_refused_setting_is_one_line_before_any_data_work(
    case: str, data_work: list[str], capfd: pytest.CaptureFixture[str]
) -> None:
    extra, key, texts = REFUSED[case]
    with pytest.raises(SystemExit) as exit_:
        main(["fit", "-c", SIR, *extra])
    assert exit_.value.code == 2
    err = capfd.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"lightning: error: {key}: "), lines[0]
    for text in texts:
        assert text in lines[0], (text, lines[0])
    assert data_work == []


def test_console_script_refuses_val_fraction_in_one_line(tmp_path: Path) -> None:
    """A real process (``python -m sir_pyg``): the library warnings and Lightning's
    start-up lines ("Seed set to 0") do not surround the message, and nothing is written
    (the demo collection would create ``data/`` under the working directory)."""
    proc = subprocess.run(
        [sys.executable, "-m", "sir_pyg", "fit", "-c", SIR, "--data.init_args.val_fraction=1.5"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == [
        "lightning: error: data.init_args.val_fraction: must be in (0, 1), got 1.5"
    ]
    assert proc.stdout == ""
    assert list(tmp_path.iterdir()) == []


def test_debug_flag_shows_usage_and_traceback(
    data_work: list[str], capfd: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ConfigError) as error:
        main(["fit", "-c", SIR, "--data.init_args.batch_size", "abc", "--debug"])
    assert error.value.key == "data.init_args.batch_size"
    assert "Expected a <class 'int'>" in str(error.value.__cause__)  # jsonargparse's text
    assert capfd.readouterr().err.startswith("usage: lightning [options] fit")
    assert data_work == []


def test_debug_environment_variable_keeps_the_constructor_error(
    monkeypatch: pytest.MonkeyPatch, data_work: list[str]
) -> None:
    monkeypatch.setenv("SIR_DEBUG", "1")
    with pytest.raises(ConfigError, match=r"^data\.init_args\.val_fraction: ") as error:
        main(["fit", "-c", SIR, "--data.init_args.val_fraction", "1.5"])
    causes = []
    cause: BaseException | None = error.value
    while cause is not None:
        causes.append(cause)
        cause = cause.__cause__ or cause.__context__
    assert any("data.val_fraction must be in (0, 1)" in str(c) for c in causes)
    assert data_work == []


def test_good_settings_keep_lightnings_start_up_lines(data_work: list[str]) -> None:
    """The lines held back until the classes are built are printed then, in order."""
    records: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: records.append(record.getMessage())  # type: ignore[method-assign]
    logger = logging.getLogger("lightning.fabric")
    logger.addHandler(handler)
    try:
        cli = main(["-c", SIR, "--trainer.accelerator", "cpu"], run=False)
        assert isinstance(cli.datamodule, DemoDataModule)
        assert any(r.startswith("Seed set to 0") for r in records), records
        with pytest.raises(SystemExit):
            records.clear()
            main(["-c", SIR, "--data.init_args.val_fraction", "1.5"], run=False)
        assert records == []  # held, then dropped with the refusal
    finally:
        logger.removeHandler(handler)
    assert data_work == []


def test_describe_parse_error_reads_jsonargparse_union_text() -> None:
    message = """Parser key "data":
  Does not validate against any of the Union subtypes
  Subtypes: [<class 'lightning.pytorch.core.datamodule.LightningDataModule'>, <class 'NoneType'>]
  Errors:
    - Problem with given class_path 'sir_pyg.data.datamodule.DemoDataModule':
        Parser key "batch_size":
          Expected a <class 'int'>. Got value: abc
    - Expected a <class 'NoneType'>
  Given value type: <class 'jsonargparse._util.NestedArg'>
  Given value: NestedArg(key='batch_size', val='abc')"""
    assert describe_parse_error(message) == (
        "data.init_args.batch_size",
        "expected an int, got 'abc'",
    )
    union = """Parser key "seed_everything":
  Does not validate against any of the Union subtypes
  Subtypes: [<class 'bool'>, <class 'int'>]
  Errors:
    - Expected a <class 'bool'>
    - Expected a <class 'int'>
  Given value type: <class 'str'>
  Given value: abc"""
    assert describe_parse_error(union) == (
        "seed_everything",
        "expected a bool or an int, got 'abc'",
    )


def test_errors_not_raised_by_the_package_are_not_refusals() -> None:
    """A ``TypeError`` of Python's (a bug) keeps its traceback: it is no refused setting."""
    from sir_pyg.data.window_dataset import check_build_workers

    with pytest.raises(TypeError) as bug:
        _ = len(None)  # type: ignore[arg-type]
    assert describe_constructor_error(bug.value) is None
    with pytest.raises(ValueError) as refusal:
        check_build_workers(-1, "data.build_workers")
    assert describe_constructor_error(refusal.value) == (
        "data.init_args.build_workers",
        "must be an int >= 0, got -1",
    )


def test_data_module_refuses_bad_settings_when_built(tmp_path: Path) -> None:
    """Without the CLI too: the constructor refuses, prepare_data never gets a bad value."""
    path = str(tmp_path / "demos.hdf5")
    for kwargs, match in (
        ({"val_fraction": 0.0}, r"data\.val_fraction must be in \(0, 1\), got 0\.0"),
        ({"val_fraction": 1.0}, r"data\.val_fraction"),
        ({"batch_size": 0}, r"data\.batch_size must be an int >= 1, got 0"),
        ({"chunk": 0}, r"data\.chunk"),
        ({"stride": 0}, r"data\.stride"),
        ({"num_workers": -1}, r"data\.num_workers must be an int >= 0, got -1"),
        ({"text_encoder": "bert"}, r"data\.text_encoder must be one of .*'minilm'.*got 'bert'"),
        ({"data_path": " "}, r"data\.data_path"),
    ):
        with pytest.raises(ValueError, match=match):
            DemoDataModule(**{"data_path": path, **kwargs})  # type: ignore[arg-type]
    DemoDataModule(path, text_encoder="MiniLM")  # the registry's names are case-insensitive
    assert not (tmp_path / "demos.hdf5").exists()
