"""Command line: a ``LightningCLI`` over sir_pyg's LightningModules and data modules.

    lightning fit -c conf/sir.yaml                      # the main job (also: make train)
    lightning fit -c conf/sir.yaml -c conf/variants/topk.yaml --trainer.max_epochs 3
    lightning fit -c conf/sir.yaml --ckpt_path last     # resume after a kill
    lightning test -c conf/sir.yaml --ckpt_path runs/sir/.../last.ckpt
    lightning fit -c conf/pretrain/crop_resnet8.yaml --print_config
    python -m sir_pyg ...                               # the same without the script

``fit``, ``validate`` and ``test`` with a :class:`~sir_pyg.data.datamodule.DemoDataModule`
first run the data stages of :mod:`sir_pyg.pipeline` (each does nothing when its output
exists): ``collect`` (when the config has a ``collect:`` section), ``pretrain`` (encoders the
scene graphs name, with a ``pretrain:`` section) and the scene-graph cache. The crop encoder
an image policy starts from (``model.init_args.image.pretrained``) is read when the model is
built, so a missing one is pre-trained (after collection) before the classes are built.
After ``fit``, the rollouts of a :class:`~sir_pyg.training.rollout_callback.RolloutEvaluation`
callback become a report in ``<default_root_dir>/report`` (``--report false``: not).

Configs name classes by import path (``class_path``/``init_args``), so every
``LightningModule``/``LightningDataModule`` of the package works without registration.
When the model is a :class:`~sir_pyg.training.PolicyModule`, its dimensions
(``node_dim``, ``edge_dim``, ``goal_dim``, ``action_dim``, ``proprio_dim``), ``views``,
``scene_graph`` and ``text_encoder`` are linked from the data module
(``link_arguments(..., apply_on="instantiate")``): configs never repeat them.

A refused setting (a parse error, or a ``ValueError``/``TypeError`` of a constructor the
CLI instantiates, all before any data work) prints one line and exits with status 2::

    lightning: error: data.init_args.batch_size: expected an int, got 'abc'

``--debug`` (anywhere on the command line) or ``SIR_DEBUG=1`` shows the usage and the
full traceback instead.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import inspect
import linecache
import logging
import re
import sys
import warnings
from argparse import ArgumentError
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import yaml
from lightning.pytorch.cli import LightningCLI

from sir_pyg.debug import DEBUG_FLAG, debug_requested

#: data-module attribute → PolicyModule argument, linked when both are instantiated.
POLICY_LINKS = (
    ("node_dim", "node_dim"),
    ("edge_dim", "edge_dim"),
    ("goal_dim", "goal_dim"),
    ("action_dim", "action_dim"),
    ("proprio_dim", "proprio_dim"),
    ("views", "views"),
    ("scene_graph", "scene_graph"),
    ("text_encoder", "text_encoder"),
)
POLICY_CLASSES = ("PolicyModule",)

PROG = "lightning"

_PACKAGE_DIR = Path(__file__).resolve().parent


class ConfigError(Exception):
    """A setting the CLI refuses: ``key`` as written after ``--`` on the command line
    (``data.init_args.batch_size``) and what is wrong with its value."""

    def __init__(self, key: str, detail: str, usage: str | None = None) -> None:
        super().__init__(f"{key}: {detail}")
        self.key = key
        self.detail = detail
        self.usage = usage


# --- jsonargparse's error text -> key and detail ---------------------------------------

# Lines of jsonargparse's error tree that only repeat the structure or the alternatives
# that were not meant (a ``None`` default makes every class setting ``Union[X, None]``).
_NOISE = re.compile(
    r"^(Does not validate against any of the Union subtypes|Subtypes: |Errors:|"
    r"Given value type: |Given value: |Expected a <class 'NoneType'>)"
)
_PARSER_KEY = re.compile(r'^Parser key "([^"]+)":\s*(.*)$')
_CLASS_PATH = re.compile(r"^Problem with given class_path '([^']+)':\s*(.*)$")
_NOT_ACCEPTED = re.compile(
    r"^(?:Option|Key) '([^']+)' is not accepted|"
    r"^(?:Group|Subcommand) '[^']+' does not accept option '([^']+)'|"
    r'^No action for (?:destination )?key "([^"]+)"'
)
_EXPECTED = re.compile(r"^Expected an? (.+?)(?:\. Got value: (.*))?$")
_GOT_VALUE = re.compile(r"^(.*?)\.? Got value: (.*)$")
_TYPE_NAME = re.compile(r"<class '(?:[\w.]*\.)?(\w+)'>")
_LITERAL = re.compile(r"^(?:typing\.)?Literal\[(.*)\]$")
#: ``Given value:`` texts that show jsonargparse's structures, not what was typed.
_STRUCTURED = re.compile(r"^(NestedArg|Namespace)\(|^\{")


def _article(noun: str) -> str:
    return ("an " if noun[:1].lower() in "aeiou" else "a ") + noun


def _expected(types: list[str], value: str | None) -> str:
    names = []
    for text in types:
        name = _TYPE_NAME.sub(r"\1", text)
        if literal := _LITERAL.match(name):
            name = "one of " + literal[1]
        elif name.isidentifier():
            name = _article(name)
        names.append(name)
    text = "expected " + " or ".join(dict.fromkeys(names))
    return f"{text}, got {value!r}" if value is not None else text


class _ErrorTree:
    """jsonargparse's indented error text: its leaves, each with the key path above it,
    the class paths it names (``Problem with given class_path``) and the values it was
    given (``Given value: ...``), by key path."""

    def __init__(self, message: str) -> None:
        path: list[tuple[int, str]] = []
        self.leaves: list[tuple[list[str], str]] = []
        self.classes: list[str] = []
        self.missing: list[str] = []
        self.given: dict[tuple[str, ...], str] = {}
        for raw in message.splitlines():
            text = raw.strip()
            if not text:
                continue
            indent = len(raw) - len(raw.lstrip())
            if text.startswith("- "):
                text, indent = text[2:].strip(), indent + 2
            while path and path[-1][0] >= indent:
                path.pop()
            if match := _PARSER_KEY.match(text):
                path.append((indent, match[1]))
                text = match[2]
            elif match := _CLASS_PATH.match(text):
                cls = _import(match[1])
                if cls is None:
                    self.missing.append(match[1])
                else:
                    self.classes.append(match[1])
                # Dataclass settings are written without ``init_args`` (scene_graph.views).
                if cls is not None and not dataclasses.is_dataclass(cls):
                    path.append((indent, "init_args"))
                text = match[2]
            if text.startswith("Given value: "):
                self.given[tuple(part for _, part in path)] = text.removeprefix("Given value: ")
            elif text and not _NOISE.match(text):
                self.leaves.append(([part for _, part in path], text))


def _init_arguments(cls: type) -> list[str]:
    """The named ``__init__`` arguments of ``cls``."""
    try:
        params = inspect.signature(cls).parameters.values()
    except (TypeError, ValueError):
        return []
    return [p.name for p in params if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


def _import(class_path: str) -> Any:
    """The object at ``class_path``, or ``None``."""
    module, _, name = class_path.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return None


def _accepted_keys(class_path: str) -> list[str]:
    """The ``__init__`` arguments of the class at ``class_path`` (empty when unknown)."""
    cls = _import(class_path)
    return _init_arguments(cls) if inspect.isclass(cls) else []


def _option_keys(parser: Any) -> list[str]:
    """Every ``--key`` of ``parser`` and its subcommand parsers, without the dashes."""
    keys: list[str] = []
    parsers = [parser]
    action = getattr(parser, "_subcommands_action", None)
    if action is not None:
        parsers += list(action.choices.values())
    for p in parsers:
        keys += [
            o.lstrip("-")
            for o in getattr(p, "_option_string_actions", {})
            if o.startswith("--") and not o.endswith("+")  # ``key+``: append to key
        ]
    return sorted(set(keys))


def _unknown(name: str, known: list[str]) -> str:
    """What to say of the unknown key ``name``, given the accepted keys ``known`` (written
    like ``name``: full keys or argument names)."""
    close = difflib.get_close_matches(name, known, n=3)
    if close:
        return "unknown key; did you mean " + " or ".join(repr(c) for c in close) + "?"
    if known and len(known) <= 40:
        return "unknown key; accepted: " + ", ".join(known)
    return "unknown key"


def describe_parse_error(message: str, parser: Any = None) -> tuple[str, str]:
    """``(key, detail)`` of a jsonargparse/argparse error message."""
    text = message.strip()
    if match := re.match(r"^unrecognized arguments: (\S+)", text):
        key = match[1].split("=", 1)[0].lstrip("-")
        return key, _unknown(key, _option_keys(parser) if parser is not None else [])
    if match := re.match(r"^argument ([^:]+): (.*)$", text, re.S):
        option = match[1].split("/")[-1].strip().lstrip("-")
        if option in ("subcommand", "{fit,validate,test,predict}") or option.startswith("{"):
            option = "subcommand"
        return option, " ".join(match[2].split())
    if match := re.match(r"^the following arguments are required: (.*)$", text):
        return match[1].split(",")[0].strip().lstrip("-"), "required, not given"
    tree = _ErrorTree(text)
    if not tree.leaves:
        return "config", " ".join(text.split())
    depth = max(len(p) for p, _ in tree.leaves)
    deepest = [(p, t) for p, t in tree.leaves if len(p) == depth]
    parts = deepest[0][0]
    key = ".".join(parts) or "config"
    texts = [t for _, t in deepest]
    for leaf in texts:
        if match := _NOT_ACCEPTED.match(leaf):
            name = next(g for g in match.groups() if g)
            known = _accepted_keys(tree.classes[-1]) if tree.classes else []
            return f"{key}.{name}" if parts else name, _unknown(name, known)
    expected = [m for m in map(_EXPECTED.match, texts) if m]
    if expected and len(expected) == len(texts):
        value = next((m[2] for m in expected if m[2] is not None), None)
        given = tree.given.get(tuple(parts))
        if value is None and given is not None and not _STRUCTURED.match(given):
            value = given
        return key, _expected([m[1] for m in expected], value)
    if tree.missing:
        reason = next((t for t in texts if not t.startswith("Expected a path")), texts[0])
        return key, f"cannot import {tree.missing[-1]!r}: {reason}"
    details = []
    if len(texts) > 1:
        # A string may also be read as a config file path: that attempt is not the error.
        texts = [t for t in texts if not t.startswith("Expected a path")] or texts
    for leaf in texts:
        if match := _GOT_VALUE.match(leaf):
            leaf = f"{match[1][:1].lower()}{match[1][1:]}, got {match[2]!r}"
        details.append(leaf)
    return key, "; ".join(dict.fromkeys(details))


# --- constructor errors -> key and detail ----------------------------------------------

_KEY_PREFIX = re.compile(
    r"^`?([A-Za-z_]\w*(?:\.\w+)*)`?(?:\s+settings\s+\[[^\]]*\])?:?\s+(.*)$", re.S
)
_UNEXPECTED_KWARG = re.compile(r"(\w+)\.__init__\(\) got an unexpected keyword argument '(\w+)'")
_COMPONENTS = ("data", "model", "trainer")


def _chain(ex: BaseException) -> list[BaseException]:
    """``ex`` and its causes, outermost first."""
    out: list[BaseException] = []
    current: BaseException | None = ex
    while current is not None and current not in out:
        out.append(current)
        current = current.__cause__ or current.__context__
    return out


def _frames(tb: TracebackType | None) -> Iterator[Any]:
    while tb is not None:
        yield tb.tb_frame
        tb = tb.tb_next


def _raised_here(ex: BaseException) -> bool:
    """Whether ``ex`` is a refusal of sir_pyg's own code: a ``raise`` statement in the
    package (not an error of Python's inside it, which is a bug and keeps its traceback)."""
    tb = ex.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    if tb is None:
        return False
    filename = tb.tb_frame.f_code.co_filename
    if not Path(filename).resolve().is_relative_to(_PACKAGE_DIR):
        return False
    return linecache.getline(filename, tb.tb_lineno).lstrip().startswith("raise ")


def _component(chain: list[BaseException]) -> str | None:
    """``data``/``model``/``trainer``/``trainer.callbacks``: what was being built."""
    from lightning.pytorch import Callback, LightningDataModule, LightningModule, Trainer

    for ex in chain:
        for frame in _frames(ex.__traceback__):
            obj = frame.f_locals.get("self")
            if isinstance(obj, Trainer):
                return "trainer"
            if isinstance(obj, LightningDataModule):
                return "data"
            if isinstance(obj, LightningModule):
                return "model"
            if isinstance(obj, Callback):
                return "trainer.callbacks"
    subtypes = re.search(
        r"Subtypes: \[<class '[\w.]*\.(LightningDataModule|LightningModule)'", str(chain[0])
    )
    if subtypes:
        return "data" if subtypes[1] == "LightningDataModule" else "model"
    return None


def _cli_key(key: str, component: str | None) -> str:
    """The command-line spelling of a key named by a constructor's message:
    ``data.batch_size`` → ``data.init_args.batch_size``; a key of a nested setting
    (``scene_graph.views``) is placed under the component being built."""
    parts = key.split(".")
    if parts[0] not in _COMPONENTS:
        if component is None:
            return key
        parts = [*component.split("."), *parts]
    if parts[0] in ("data", "model") and parts[1:2] != ["init_args"]:
        parts.insert(1, "init_args")
    return ".".join(parts)


def _allowed_arguments(name: str, chain: list[BaseException]) -> list[str]:
    """The ``__init__`` arguments of the class ``name`` seen from where the innermost
    exception of ``chain`` was raised."""
    for ex in reversed(chain):
        for frame in reversed(list(_frames(ex.__traceback__))):
            cls = frame.f_locals.get(name, frame.f_globals.get(name))
            if inspect.isclass(cls):
                return _init_arguments(cls)
    return []


def describe_constructor_error(ex: BaseException) -> tuple[str, str] | None:
    """``(key, detail)`` of a ``ValueError``/``TypeError`` raised for a bad setting while
    the CLI instantiates its classes, or ``None`` when it is not one (a bug)."""
    chain = _chain(ex)
    own = next(
        (e for e in chain if isinstance(e, (ValueError, TypeError)) and _raised_here(e)), None
    )
    component = _component(chain)
    if own is not None:
        message = str(own)
    elif component == "trainer":
        # Lightning's Trainer checks its settings in its constructor (accelerator, ...).
        message = str(ex)
    else:
        # The project's error can sit in jsonargparse's union text only (when the
        # ``None`` alternative was tried first and became the cause).
        texts = [t for _, t in _ErrorTree(str(ex)).leaves]
        found = [t for t in texts if (m := _KEY_PREFIX.match(t)) and "." in m[1]]
        if not found:
            return None
        message = found[0]
    message = " ".join(message.split())
    match = _KEY_PREFIX.match(message)
    if match and ("." in match[1] or match[1] in _COMPONENTS):
        key, detail = _cli_key(match[1], component), match[2]
    elif component == "trainer" and (named := re.search(r"`(\w+)[=`]", message)):
        key, detail = f"trainer.{named[1]}", message
    else:
        key, detail = component or "config", message
    if kwarg := _UNEXPECTED_KWARG.search(detail):
        known = _allowed_arguments(kwarg[1], chain)
        return f"{key}.{kwarg[2]}", _unknown(kwarg[2], known)
    return key, detail


# --- Lightning's start-up log lines ----------------------------------------------------


class _HeldRecord(logging.Filter):
    """Holds, instead of printing, what one handler is given (see :class:`_HeldLogs`)."""

    def __init__(self, handler: logging.Handler, held: list[tuple[logging.Handler, Any]]):
        super().__init__()
        self.handler = handler
        self.held = held

    def filter(self, record: logging.LogRecord) -> bool:
        self.held.append((self.handler, record))
        return False


class _HeldLogs:
    """Holds Lightning's log lines from the end of parsing until the classes are built, so
    that a refused setting is the only line printed ("Seed set to 0" comes before the
    classes are built); on success they are printed, in their order."""

    def __init__(self) -> None:
        self.filters: list[_HeldRecord] = []
        self.held: list[tuple[logging.Handler, Any]] = []

    def hold(self) -> None:
        for name in ("lightning.pytorch", "lightning.fabric", ""):
            for handler in logging.getLogger(name).handlers:
                held = _HeldRecord(handler, self.held)
                handler.addFilter(held)
                self.filters.append(held)

    def release(self, show: bool = True) -> None:
        for held in self.filters:
            held.handler.removeFilter(held)
        records, self.filters, self.held = self.held, [], []
        if show:
            for handler, record in records:
                handler.handle(record)


class SirCLI(LightningCLI):
    """``LightningCLI`` that links the data module's dimensions into policy models and
    reports a refused setting as a :class:`ConfigError`."""

    link_policy: bool = False
    held_logs: _HeldLogs | None = None

    def init_parser(self, **kwargs: Any) -> Any:
        # Parse errors raise (instead of printing the whole usage), so that parse_arguments
        # can reduce them to one line.
        kwargs.setdefault("exit_on_error", False)
        return super().init_parser(**kwargs)

    def parse_arguments(self, parser: Any, args: Any) -> None:
        try:
            super().parse_arguments(parser, args)
        except ArgumentError as ex:
            # The usage (shown with --debug) of the subcommand given, like jsonargparse's.
            given = args if isinstance(args, (list, tuple)) else sys.argv[1:]
            subparsers = getattr(self, "_subcommand_parsers", {})
            name = next((a for a in given if a in subparsers), None)
            sub = getattr(ex, "subcommand_parser", None) or subparsers.get(name, parser)
            key, detail = describe_parse_error(str(ex), sub)
            raise ConfigError(key, detail, usage=sub.format_usage()) from ex
        if self.held_logs is not None:
            self.held_logs.hold()

    def instantiate_classes(self) -> None:
        try:
            self.pretrain_image_backbone()
            super().instantiate_classes()
        except (ValueError, TypeError) as ex:
            refused = describe_constructor_error(ex)
            if refused is None:
                raise
            raise ConfigError(*refused) from ex

    def after_instantiate_classes(self) -> None:
        if self.held_logs is not None:
            self.held_logs.release()
        super().after_instantiate_classes()
        # Lightning's default checkpoint writer can leave a truncated last.ckpt when killed
        # while $TMPDIR is on another filesystem (see AtomicCheckpointIO); a plugin the
        # user configured is kept.
        from lightning.pytorch.plugins.io import TorchCheckpointIO

        from sir_pyg.training.atomic_checkpoint_io import AtomicCheckpointIO

        strategy = getattr(getattr(self, "trainer", None), "strategy", None)
        if strategy is not None and type(strategy.checkpoint_io) is TorchCheckpointIO:
            strategy.checkpoint_io = AtomicCheckpointIO()

    def before_instantiate_classes(self) -> None:
        """Run folders follow ``trainer.default_root_dir``: a ``ModelCheckpoint`` without
        ``dirpath`` writes to ``<root>/checkpoints`` (so ``--ckpt_path last`` finds the last
        checkpoint of a killed run) and a ``RolloutEvaluation`` with a relative
        ``out_dir`` writes under ``<root>``; variant configs then only set the root."""
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        trainer = cfg.get("trainer")
        if trainer is None:
            return
        root = trainer.get("default_root_dir") or "."
        for cb in trainer.get("callbacks") or []:
            path = str(cb.get("class_path", "")) if hasattr(cb, "get") else ""
            args = cb.get("init_args") if hasattr(cb, "get") else None
            if args is None:
                continue
            if path.endswith("ModelCheckpoint") and args.get("dirpath") is None:
                args["dirpath"] = str(Path(root) / "checkpoints")
            if path.endswith("RolloutEvaluation"):
                out = args.get("out_dir")
                if out is not None and not Path(str(out)).is_absolute():
                    args["out_dir"] = str(Path(root) / str(out))

    def add_arguments_to_parser(self, parser: Any) -> None:
        from sir_pyg.pipeline.collect import DemoCollection
        from sir_pyg.pipeline.pretrain import EncoderPretraining
        from sir_pyg.pretrain.segmenter import SegmenterTraining

        parser.add_argument(
            "--collect",
            type=DemoCollection | None,
            default=None,
            help="collect the missing demos of data.data_path with the scripted experts "
            "before fitting (sir_pyg.pipeline.collect)",
        )
        parser.add_argument(
            "--pretrain",
            type=EncoderPretraining | None,
            default=None,
            help="pre-train the missing encoders that data.scene_graph and "
            "model.init_args.image.pretrained name before fitting (sir_pyg.pipeline.pretrain)",
        )
        parser.add_argument(
            "--segmenter",
            type=SegmenterTraining | None,
            default=None,
            help="train the instance segmenter that data.scene_graph.segmenter names when "
            "it is missing (sir_pyg.pipeline.pretrain, sir_pyg.pretrain.segmenter)",
        )
        parser.add_argument(
            "--report",
            type=bool,
            default=True,
            help="after fit, build the report of the RolloutEvaluation rollouts in "
            "<default_root_dir>/report (sir_pyg.pipeline.report)",
        )
        if self.link_policy:
            for source, target in POLICY_LINKS:
                parser.link_arguments(
                    f"data.{source}", f"model.init_args.{target}", apply_on="instantiate"
                )

    # --- the stages of sir_pyg.pipeline around the subcommand ---------------------------------

    def _stage_settings(self, key: str) -> Any:
        cfg = self.config_init[self.subcommand] if self.subcommand else self.config_init
        return cfg.get(key)

    def image_backbone(self) -> str | None:
        """The crop-encoder checkpoint the model's image encoder starts from
        (``model.init_args.image.pretrained`` with ``backbone: crop_encoder``, when the
        observation reads the image settings), or ``None``.

        Raises:
            ValueError: the image settings are refused (the message names the key).
        """
        if not self.link_policy:
            return None
        from sir_pyg.policies.settings import resolve_settings

        section = self.config[self.subcommand] if self.subcommand else self.config
        args = section.get("model.init_args")
        if args is None:
            return None

        def plain(value: Any) -> Any:
            return value.as_dict() if hasattr(value, "as_dict") else value

        observation, head = args.get("observation", "graph"), args.get("head", "diffusion")
        image = resolve_settings(
            observation, head, {"image": plain(args.get("image"))}, plain(args.get("encoder"))
        )["image"]
        return getattr(image, "pretrained", None)

    def pretrain_image_backbone(self) -> None:
        """Train the crop encoder that the model's image encoder starts from when it is
        missing, before the classes are built (the encoder reads the file when built): the
        data stages up to pre-training, on classes built from the config with the image
        encoder's default settings in place of its own, so that every other refusal still
        comes before any data work."""
        path = self.image_backbone()
        if path is None or Path(path).is_file():
            return
        config = self.config.clone()
        section = config[self.subcommand] if self.subcommand else config
        section["model.init_args.image"] = None
        section["model.init_args.encoder"] = None
        # ``instantiate`` since jsonargparse 4.49; LightningCLI itself still calls the old name.
        instantiate = getattr(self.parser, "instantiate", None) or self.parser.instantiate_classes
        init = instantiate(config)
        init = init[self.subcommand] if self.subcommand else init
        if self.held_logs is not None:  # the settings are good: show the pre-training's lines
            self.held_logs.release()
        self._data_stages(init.get("data"), init, upto="pretrain")

    def run_data_stages(self, upto: str = "cache") -> None:
        """Collect, pre-train and build the cache (stages of :mod:`sir_pyg.pipeline`, in
        that order, stopping after ``upto``) for the instantiated data module."""
        init = self.config_init[self.subcommand] if self.subcommand else self.config_init
        self._data_stages(getattr(self, "datamodule", None), init, upto)

    def _data_stages(self, data: Any, init: Any, upto: str) -> None:
        from sir_pyg.data.datamodule import DemoDataModule
        from sir_pyg.pipeline import build_cache, collect_demos, pretrain_encoders

        collect, pretrain = init.get("collect"), init.get("pretrain")
        if not isinstance(data, DemoDataModule):
            for key, value in (("collect", collect), ("pretrain", pretrain)):
                if value is not None:
                    raise ConfigError(
                        key, f"needs a DemoDataModule as data, got {type(data).__name__}"
                    )
            return
        if collect is not None:
            collect_demos(data.data_path, collect, data.scene_graph.cameras, data.progress)
        if upto == "collect":
            return
        pretrain_encoders(
            data.data_path,
            data.scene_graph,
            pretrain,
            init.get("segmenter"),
            image_backbone=self.image_backbone(),
        )
        if upto == "pretrain":
            return
        build_cache(data)

    def before_fit(self) -> None:
        self.run_data_stages()

    def before_validate(self) -> None:
        self.run_data_stages()

    def before_test(self) -> None:
        self.run_data_stages()

    def after_fit(self) -> None:
        if not self._stage_settings("report") or not self.trainer.is_global_zero:
            return
        import json

        from sir_pyg.constants import REC_MODEL, UNTRAINED_SUFFIX
        from sir_pyg.pipeline.report import report_rollouts
        from sir_pyg.training.rollout_callback import UNTRAINED_FILE, RolloutEvaluation

        def own_model(path: Path) -> bool:
            """Whether the untrained baseline's records carry their own model name (files
            written before they did share the trained records' episode keys)."""
            try:
                with path.open(encoding="utf-8") as f:
                    first = json.loads(f.readline())
            except (OSError, ValueError):
                return False
            model = first.get(REC_MODEL) if isinstance(first, dict) else None
            return isinstance(model, str) and model.endswith(UNTRAINED_SUFFIX)

        root = Path(self.trainer.default_root_dir)
        for cb in self.trainer.callbacks:  # type: ignore[attr-defined]
            if not isinstance(cb, RolloutEvaluation):
                continue
            # The last evaluation only: every evaluation holds the same episode ids, which
            # a report refuses to mix; the untrained baseline (model "<model>_untrained")
            # sits beside it.
            files = sorted(Path(cb.out_dir).glob("epoch_*.jsonl"))[-1:]
            if not files:
                continue
            untrained = files[0].with_name(UNTRAINED_FILE)
            if untrained.is_file() and own_model(untrained):
                files.append(untrained)
            title = f"{root.name}: {' + '.join(p.stem for p in files)}"
            path = report_rollouts(files, root / "report", title=title)
            print(f"report: {path}", file=sys.stderr)


def _model_class(args: Sequence[str]) -> str | None:
    """The model ``class_path`` named by the command line or its ``-c`` configs (the last
    one wins), without parsing them with the CLI."""
    found: str | None = None
    items = list(args)
    for i, arg in enumerate(items):
        value: str | None = None
        if arg in ("-c", "--config") and i + 1 < len(items):
            path = Path(items[i + 1])
            if path.is_file():
                try:
                    cfg = yaml.safe_load(path.read_text()) or {}
                except yaml.YAMLError:
                    continue  # the CLI's parser reports it
                model = cfg.get("model") if isinstance(cfg, dict) else None
                if isinstance(model, dict) and "class_path" in model:
                    value = str(model["class_path"])
        elif arg in ("--model", "--model.class_path") and i + 1 < len(items):
            value = items[i + 1]
        elif arg.startswith(("--model=", "--model.class_path=")):
            value = arg.split("=", 1)[1]
        if value is not None:
            found = value
    return found


def main(args: Sequence[str] | None = None, run: bool = True) -> LightningCLI:
    """Run the CLI on ``args`` (default: the process's command line); ``run=False`` parses
    and instantiates the classes only.

    A refused setting prints ``lightning: error: <key>: <detail>`` to stderr and exits
    with status 2 (``SystemExit``); with ``--debug`` or ``SIR_DEBUG=1`` the usage and the
    :class:`ConfigError` with its full traceback instead.
    """
    argv = list(args) if args is not None else sys.argv[1:]
    debug = debug_requested(argv)
    if DEBUG_FLAG in argv:
        argv = [a for a in argv if a != DEBUG_FLAG]
        if args is None:
            sys.argv[1:] = argv
        else:
            args = argv
    # torch_geometric's import calls the deprecated torch.jit.script: a warning on every
    # command that is not the user's to act on.
    warnings.filterwarnings("ignore", message=r"`torch\.jit\.script` is deprecated")
    model = _model_class(argv) or ""
    held = _HeldLogs()
    cls = type(
        "SirCLI",
        (SirCLI,),
        {"link_policy": model.rsplit(".", 1)[-1] in POLICY_CLASSES, "held_logs": held},
    )
    refused = False
    try:
        try:
            return cls(
                subclass_mode_model=True,
                subclass_mode_data=True,
                save_config_kwargs={"overwrite": True},
                args=list(args) if args is not None else None,
                run=run,
                auto_configure_optimizers=False,
            )
        except ArgumentError as ex:
            # A parse outside parse_arguments: the hyperparameters of --ckpt_path.
            raise ConfigError(*describe_parse_error(str(ex))) from ex
    except ConfigError as err:
        refused = not debug
        if debug:
            if err.usage:
                sys.stderr.write(err.usage)
            raise
        sys.stderr.write(f"{PROG}: error: {err}\n")
        raise SystemExit(2) from None
    finally:
        held.release(show=not refused)


def console() -> None:
    """Entry point of the ``lightning`` console script."""
    main()
