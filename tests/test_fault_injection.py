"""Fault injection (issue 21): each long stage is SIGKILLed at seeded-random points while it
works, resumed until it finishes, and compared with an uninterrupted run of the same settings.

* collection (``python -m sir_pyg.envs.collect``): identical demos, slot by slot;
* scene-graph cache build (:class:`~sir_pyg.data.window_dataset.DemoWindowDataset`): never a
  loadable partial cache, and the final cache equal, tensor by tensor, to an uninterrupted
  build's;
* training (``python -m sir_pyg fit ... --ckpt_path last``): at most the epoch in progress
  lost per kill, the same final epoch, step, optimizer and schedule state, and a final
  validation loss within one epoch's change of the uninterrupted run's;
* rollouts (:func:`sir_pyg.eval.runner.run`): the same episode set, no duplicate.

Every stage runs in its own process, started as a shell would start it. Kill points are drawn
from ``random.Random(<seed>)`` and placed by progress evidence (the tqdm count on stderr, the
file growing, a checkpoint or a temporary file appearing, the JSONL line count) so that each
kill lands *during* work, never before it starts; every kill must hit a running process.
Where a kill waits a random delay after such evidence, the delay is a fraction of the unit of
work (a demo, an epoch) as timed on the uninterrupted run, or short next to it, so that a
slower machine moves the kills, not the outcome.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
#: One thread per stage process, as in tests/training/test_resume.py: the 2 cores are shared
#: with the poller, and a fixed thread count keeps every run's arithmetic the same.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
#: Seconds a stage may take to show the progress a kill waits for.
PROGRESS_TIMEOUT = 300.0


# --- running and killing a stage -------------------------------------------------------------


class Stage:
    """One run of a stage in a subprocess of its own session; its stderr is collected by a
    thread as it comes (tqdm's ``\\r`` updates included)."""

    def __init__(self, argv: list[str], cwd: Path, env: dict[str, str] | None = None) -> None:
        self.argv = argv
        self.proc = subprocess.Popen(
            argv,
            cwd=cwd,
            env=env or ENV,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        self._err = bytearray()
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()

    def _drain(self) -> None:
        assert self.proc.stderr is not None
        while chunk := os.read(self.proc.stderr.fileno(), 1 << 16):
            self._err += chunk

    @property
    def stderr(self) -> str:
        return bytes(self._err).decode(errors="replace").replace("\r", "\n")

    def tail(self, n: int = 3000) -> str:
        return f"$ {' '.join(self.argv[:6])} ...\n{self.stderr[-n:]}"

    def wait_until(
        self,
        ready: Callable[[], bool],
        what: str,
        poll: float = 0.02,
        timeout: float = PROGRESS_TIMEOUT,
    ) -> None:
        """Poll ``ready()`` until true; raise if the run ends or ``timeout`` passes first."""
        deadline = time.monotonic() + timeout
        while not ready():
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"the run ended (exit {self.proc.returncode}) before {what}\n{self.tail()}"
                )
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout:.0f} s\n{self.tail()}")
            if poll:
                time.sleep(poll)

    def sigkill(self) -> None:
        """``kill -9`` of the stage's main process; it must still have been working."""
        self.proc.send_signal(signal.SIGKILL)
        code = self.proc.wait(60)
        self._reader.join(10)
        assert code == -signal.SIGKILL, (
            f"the run had ended (exit {code}) before the kill\n{self.tail()}"
        )

    def finish(self, timeout: float = 600) -> None:
        code = self.proc.wait(timeout)
        self._reader.join(10)
        assert code == 0, f"exit {code}\n{self.tail()}"

    def cleanup(self) -> None:
        """Kill whatever of the run's process group is left (a failed test's run)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(60)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)


@pytest.fixture()
def launch() -> Iterator[Callable[..., Stage]]:
    started: list[Stage] = []

    def start(argv: list[str], cwd: Path, env: dict[str, str] | None = None) -> Stage:
        stage = Stage(argv, cwd, env)
        started.append(stage)
        return stage

    yield start
    for stage in started:
        stage.cleanup()


def tqdm_count(stage: Stage, desc: str) -> int:
    """The count of the last ``desc`` tqdm update on the stage's stderr; -1 before any."""
    found = re.findall(rf"{re.escape(desc)}[^\n|]*:[^\n]*?\|\s*(\d+)/\d+", stage.stderr)
    return int(found[-1]) if found else -1


def at_least(value: Callable[[], int], n: int) -> Callable[[], bool]:
    return lambda: value() >= n


def changes(value: Callable[[], Any]) -> Callable[[], bool]:
    """A predicate that turns true once ``value()`` differs from what it is now."""
    before = value()
    return lambda: value() != before


def size_of(path: Path) -> int:
    try:
        return path.stat().st_size
    except FileNotFoundError:
        return -1


# --- collection ------------------------------------------------------------------------------

COLLECT_DEMOS = 5


def collect_argv(out: Path, progress: bool = True) -> list[str]:
    argv = [sys.executable, "-m", "sir_pyg.envs.collect", "--out", str(out)]
    argv += ["--tasks", "lift_red_cube", "--demos-per-task", str(COLLECT_DEMOS)]
    argv += ["--image-size", "32", "--workers", "1", "--cameras", "agentview_left"]
    return argv + ([] if progress else ["--no-progress"])


def demos_by_slot(path: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """Every complete demo of ``path`` by slot ``(task, ep_meta episode)``: its ``ep_meta``,
    attributes, and every dataset (actions, states, each ``obs/*``) as an array."""
    import h5py

    from sir_pyg.data.hdf5 import DemoReader

    out: dict[tuple[str, int], dict[str, Any]] = {}
    with DemoReader(path) as reader:
        keys = reader.demo_keys
        for key in keys:  # every listed demo reads back, step by step, checksums included
            assert len(list(reader.iter_observations(key))) == reader.num_steps(key)
    with h5py.File(path, "r") as f:
        for key in keys:
            group = f["data"][key]
            meta = json.loads(group.attrs["ep_meta"])
            arrays: dict[str, np.ndarray] = {}
            group.visititems(
                lambda name, obj, arrays=arrays: (
                    arrays.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None
                )
            )
            attrs = {k: v for k, v in group.attrs.items() if k != "ep_meta"}
            slot = (meta["task"], int(meta["episode"]))
            assert slot not in out, f"{path}: slot {slot} twice ({out[slot]['key']}, {key})"
            out[slot] = {"key": key, "meta": meta, "attrs": attrs, "arrays": arrays}
    return out


def tmp_groups(path: Path) -> list[str]:
    import h5py

    with h5py.File(path, "r") as f:
        return [k for k in f["data"] if k.startswith("_tmp_")]


@pytest.mark.slow
def test_collection_killed_three_times_gives_identical_demos(
    tmp_path: Path, launch: Callable[..., Stage]
) -> None:
    pytest.importorskip("robosuite")
    rng = random.Random(0)
    ref, out = tmp_path / "ref.hdf5", tmp_path / "killed.hdf5"
    t0 = time.monotonic()
    launch(collect_argv(ref, progress=False), tmp_path).finish()
    per_demo = (time.monotonic() - t0) / COLLECT_DEMOS

    kept: list[tuple[str, int]] = []
    for kill in range(3):
        stage = launch(collect_argv(out), tmp_path)
        if kill == 0:  # into the writing of this run's second demo: the file grows
            demos = functools.partial(tqdm_count, stage, "demos")
            stage.wait_until(at_least(demos, 1), "the first demo")
            stage.wait_until(changes(functools.partial(size_of, out)), "the file growing", poll=0)
        else:  # k finished demos of this run, then a fraction of a demo's time
            done = rng.randint(0, 1) if kill == 1 else 0
            demos = functools.partial(tqdm_count, stage, "demos")
            stage.wait_until(at_least(demos, done), f"{done} demo(s)")
            time.sleep(rng.uniform(0.1, 0.5) * per_demo)
        stage.sigkill()
        slots = sorted(demos_by_slot(out))  # a killed run leaves only complete demos
        assert set(kept) <= set(slots), (kept, slots)  # and loses no finished one
        assert len(slots) < COLLECT_DEMOS, f"kill {kill} came after the last demo"
        kept = slots
    launch(collect_argv(out), tmp_path).finish()

    want, got = demos_by_slot(ref), demos_by_slot(out)
    assert sorted(got) == sorted(want) == [("lift_red_cube", i) for i in range(COLLECT_DEMOS)]
    assert tmp_groups(out) == []
    for slot, w in want.items():
        g = got[slot]
        assert g["meta"] == w["meta"], slot  # seed, attempt, instruction, ids, ...
        assert g["attrs"] == w["attrs"], slot
        assert sorted(g["arrays"]) == sorted(w["arrays"]), slot
        assert {"actions", "states", "obs/agentview_left_image"} <= set(w["arrays"])
        for name, a in w["arrays"].items():
            b = g["arrays"][name]
            assert (a.dtype, a.shape) == (b.dtype, b.shape), (slot, name)
            np.testing.assert_array_equal(b, a, err_msg=f"{slot} {name}")


# --- scene-graph cache build -----------------------------------------------------------------

CACHE_DEMOS, CACHE_STEPS = 8, 150

#: The build as a user's script would run it: label + box features as in
#: tests/data/test_window_dataset.py, the hashing text encoder, progress on stderr.
_CACHE_SCRIPT = """
import sys
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.data.window_dataset import DemoWindowDataset
from sir_pyg.text import HashingTextEncoder
config = SceneGraphConfig(
    modalities=("label", "box"),
    cameras=("left", "right"),
    labels=("table", "robot", "gripper", "cube"),
    aliases={f"cube_{i}": "cube" for i in range(9)},
)
ds = DemoWindowDataset(sys.argv[1], config, text_encoder=HashingTextEncoder(32),
                       cache_dir=sys.argv[2], progress=True)
print(ds.cache_file.name, len(ds), file=sys.stderr)
"""


@pytest.fixture(scope="module")
def cache_demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 demos × 150 steps of synthetic frames (three distinct ones per demo, cycled, to
    keep writing cheap): a build long enough to be killed at many points."""
    from sir_pyg.data.hdf5 import DemoWriter
    from sir_pyg.data.synthetic import synthetic_observation

    path = tmp_path_factory.mktemp("cache_demos") / "demos.hdf5"
    with DemoWriter(path) as writer:
        for demo in range(CACHE_DEMOS):
            frames = [
                synthetic_observation(seed=10 * demo + k, num_objects=3, size=32) for k in (0, 1, 2)
            ]
            steps = [frames[t % 3] for t in range(CACHE_STEPS)]
            actions = np.random.default_rng(demo).normal(size=(CACHE_STEPS, 4))
            writer.append_demo(steps, actions.astype(np.float32), np.zeros((CACHE_STEPS, 2)))
    return path


#: Prepended to the build for the kill inside ``torch.save``: the cache's temporary file is
#: written through a file object whose writes each take a few milliseconds, as on a slow disk.
#: Without it the archive goes out in one burst at close, a window a poller on a loaded
#: 2-core machine can miss; the code under test (temporary name, save, rename) is unchanged.
_SLOW_SAVE = """
import time, torch
_save = torch.save
class _SlowFile:
    def __init__(self, path):
        self._f = open(path, "wb")
    def write(self, data):
        time.sleep(0.005)
        n = self._f.write(data)
        self._f.flush()
        return n
    def flush(self):
        self._f.flush()
    def close(self):
        self._f.close()
def _slow_save(obj, f, *args, **kwargs):
    if ".tmp" not in str(f):
        return _save(obj, f, *args, **kwargs)
    out = _SlowFile(f)
    try:
        return _save(obj, out, *args, **kwargs)
    finally:
        out.close()
torch.save = _slow_save
"""


def cache_argv(demo_file: Path, cache_dir: Path, slow_save: bool = False) -> list[str]:
    script = (_SLOW_SAVE if slow_save else "") + _CACHE_SCRIPT
    return [sys.executable, "-c", script, str(demo_file), str(cache_dir)]


def assert_same_payload(got: Any, want: Any, where: str = "cache") -> None:
    """Every tensor equal (dtype, shape, values), every other value equal, same keys."""
    import torch

    if isinstance(want, torch.Tensor):
        assert isinstance(got, torch.Tensor), where
        assert (got.dtype, got.shape) == (want.dtype, want.shape), where
        assert torch.equal(got, want), where
    elif isinstance(want, dict):
        assert isinstance(got, dict) and list(got) == list(want), (where, list(got), list(want))
        for key in want:
            assert_same_payload(got[key], want[key], f"{where}[{key!r}]")
    elif isinstance(want, list | tuple):
        assert type(got) is type(want) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want)):
            assert_same_payload(g, w, f"{where}[{i}]")
    else:
        assert got == want, where


def test_cache_build_killed_three_times_leaves_no_partial_cache_and_rebuilds_it_equal(
    cache_demo_file: Path, tmp_path: Path, launch: Callable[..., Stage]
) -> None:
    import torch

    rng = random.Random(1)
    samples = CACHE_DEMOS * CACHE_STEPS
    ref_dir, cache_dir = tmp_path / "ref_cache", tmp_path / "cache"
    ref = launch(cache_argv(cache_demo_file, ref_dir), tmp_path)
    ref.finish()
    (ref_file,) = ref_dir.glob("*.pt")
    assert f"{ref_file.name} {samples}" in ref.stderr

    def temporary() -> list[Path]:
        return [p for p in cache_dir.glob("*") if ".tmp" in p.name] if cache_dir.is_dir() else []

    for kill in range(3):
        stage = launch(cache_argv(cache_demo_file, cache_dir, slow_save=kill == 1), tmp_path)
        if kill == 1:  # in torch.save of the finished payload, part of its archive written
            leftovers = set(temporary())

            def partly_written(before: set[Path] = leftovers) -> bool:
                return any(size_of(p) > 0 for p in set(temporary()) - before)

            stage.wait_until(partly_written, "part of the cache's temporary file")
        else:  # part of the samples built (the bar counts whole demos)
            at = int(rng.uniform(0.2, 0.6) * samples)
            built = functools.partial(tqdm_count, stage, "scene graphs")
            stage.wait_until(at_least(built, at), f"{at} samples")
            time.sleep(rng.uniform(0.0, 0.05))
        stage.sigkill()
        # Nothing a later build would load: the cache's name does not exist, and what is
        # left (the temporary file of a kill in torch.save) is no *.pt file.
        assert not (cache_dir / ref_file.name).exists(), f"kill {kill}: a cache was left"
        assert not list(cache_dir.glob("*.pt")), f"kill {kill}"
        if kill == 1:
            (partial,) = set(temporary()) - leftovers
            with pytest.raises(Exception):  # noqa: B017 - truncated: any load error
                torch.load(partial, weights_only=True)
    final = launch(cache_argv(cache_demo_file, cache_dir), tmp_path)
    final.finish()
    assert f"{ref_file.name} {samples}" in final.stderr  # the same key: same settings, file
    want = torch.load(ref_file, weights_only=True)
    got = torch.load(cache_dir / ref_file.name, weights_only=True)
    assert_same_payload(got, want)


# --- training --------------------------------------------------------------------------------

TRAIN_EPOCHS = 7


def train_argv(demo_file: Path, root: Path) -> list[str]:
    """tests/training/test_resume.py's tiny ``fit`` (label + box, hashing text encoder,
    batch 2, CPU), resuming from ``last.ckpt`` when there is one."""
    sys.path.insert(0, str(ROOT / "tests" / "training"))
    try:
        from test_resume import cli_args
    finally:
        sys.path.remove(str(ROOT / "tests" / "training"))
    return cli_args(demo_file, root, TRAIN_EPOCHS)


class CheckpointWatch:
    """Counts the (atomic, by rename) rewrites of ``last.ckpt``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.seen = self._id()
        self.writes = 0

    def _id(self) -> tuple[int, int] | None:
        try:
            st = self.path.stat()
        except FileNotFoundError:
            return None
        return (st.st_ino, st.st_mtime_ns)

    def poll(self) -> int:
        now = self._id()
        if now is not None and now != self.seen:
            self.seen = now
            self.writes += 1
        return self.writes


def load_ckpt(path: Path) -> dict[str, Any]:
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


def val_losses(root: Path) -> list[dict[int, float]]:
    """``global step → val/loss`` of each TensorBoard run under ``root`` (one per launch)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    runs = sorted(
        (root / "lightning_logs").glob("version_*"), key=lambda p: int(p.name.split("_")[1])
    )
    out = []
    for run in runs:
        acc = EventAccumulator(str(run))
        acc.Reload()
        out.append({e.step: e.value for e in acc.Scalars("val/loss")})
    return out


@pytest.fixture(scope="module")
def training_runs(
    tiny_demo_file: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[dict[str, Any]]:
    """An uninterrupted tiny fit of TRAIN_EPOCHS epochs, and the same fit SIGKILLed three
    times (mid-epoch, mid-checkpoint-write, mid-epoch) and resumed with ``--ckpt_path last``
    until it finished; then ``validate`` of both final checkpoints. The CLI's
    AtomicCheckpointIO writes ``.<name>.tmp<pid>`` beside the checkpoint, then renames it
    over the checkpoint: such a file appearing is a checkpoint being written."""
    pytest.importorskip("tensorboard")
    rng = random.Random(2)
    base = tmp_path_factory.mktemp("fault_training")
    stages: list[Stage] = []

    def start(root: Path, tmpdir: Path) -> Stage:
        tmpdir.mkdir(exist_ok=True)
        stage = Stage(train_argv(tiny_demo_file, root), base, {**ENV, "TMPDIR": str(tmpdir)})
        stages.append(stage)
        return stage

    try:
        ref_root = base / "ref"
        ref_watch = CheckpointWatch(ref_root / "checkpoints" / "last.ckpt")
        ref = start(ref_root, base / "ref_tmp")
        times = []
        while ref.proc.poll() is None:  # epoch ends, for the epoch time
            if ref_watch.writes < ref_watch.poll():
                times.append(time.monotonic())
            time.sleep(0.02)
        ref.finish()
        epoch_s = float(np.median(np.diff(times))) if len(times) > 2 else 2.0

        root, tmpdir = base / "killed", base / "killed_tmp"
        last = root / "checkpoints" / "last.ckpt"
        kills: list[dict[str, Any]] = []
        for kill in range(3):
            watch = CheckpointWatch(last)
            stage = start(root, tmpdir)
            epochs = 1 if kill == 1 else rng.randint(1, 2)
            stage.wait_until(at_least(watch.poll, epochs), f"{epochs} epoch end(s)")
            done = int(load_ckpt(last)["epoch"])  # the last finished epoch
            if kill == 1:  # into the next checkpoint write: its temporary file appears
                # (AtomicCheckpointIO writes .<name>.tmp<pid> beside the checkpoint)
                ckpts = last.parent

                def temporaries(ckpts: Path = ckpts) -> list[Path]:
                    return [p for p in ckpts.iterdir() if re.fullmatch(r"\..+\.tmp\d+", p.name)]

                stage.wait_until(lambda: bool(temporaries()), "a checkpoint write", poll=0)
                stage.sigkill()
                orphans = temporaries()
            else:  # a fraction of the next epoch
                time.sleep(rng.uniform(0.1, 0.8) * epoch_s)
                stage.sigkill()
                orphans = []
            after = load_ckpt(last)  # loads: never a half-written last.ckpt
            kills.append(
                {
                    "done": done,
                    "epoch": int(after["epoch"]),
                    "orphans": {p.name: p.stat().st_size for p in orphans},
                }
            )
        final = start(root, tmpdir)
        final.finish()

        def validate(ckpt: Path, at: Path) -> float:
            """``validate`` of ``ckpt``, seeded as the config is: the same noise draws."""
            argv = train_argv(tiny_demo_file, at)
            argv[argv.index("fit")] = "validate"
            argv[argv.index("--ckpt_path") + 1] = str(ckpt)
            stage = Stage(argv, base)
            stages.append(stage)
            stage.finish()
            ((loss,),) = (list(v.values()) for v in val_losses(at))
            return loss

        ref_last = ref_root / "checkpoints" / "last.ckpt"
        yield {
            "ref": load_ckpt(ref_last),
            "ref_val": val_losses(ref_root),
            "ref_validate": validate(ref_last, base / "validate_ref"),
            "got": load_ckpt(last),
            "got_val": val_losses(root),
            "got_validate": validate(last, base / "validate_killed"),
            "kills": kills,
        }
    finally:
        for stage in stages:
            stage.cleanup()


@pytest.mark.slow
def test_training_killed_three_times_ends_within_one_epoch(training_runs: dict[str, Any]) -> None:
    """What "training within one epoch" is taken to mean, asserted exactly where it can be:

    * every kill loses at most the epoch in progress: ``last.ckpt`` always loads and holds
      the last finished epoch (a kill inside a checkpoint write leaves the previous one);
    * each relaunch resumes at the epoch after ``last.ckpt`` (not from scratch, not from
      the best checkpoint), and the part before the first kill is the uninterrupted run's,
      bit for bit (same seed, same schedule);
    * the finished run has the uninterrupted run's final epoch, global step, loop
      counters, learning-rate schedule state and optimizer step counts, exactly;
    * the final model's validation loss is within one epoch's change of the uninterrupted
      run's: ``|got - want| <= max_e |want[e] - want[e-1]|`` (``want[e]``: the loss the
      uninterrupted run logged after epoch ``e``). Both final checkpoints are validated
      by ``validate`` with the config's seed, so both see the same noise draws of the
      diffusion loss and the difference is the weights' alone (the logged losses of two
      runs differ by up to ~0.2 from the noise draws alone: measured).

    The weights are not compared bit for bit here: a resumed launch re-seeds its RNG and
    its shuffling, so its epochs differ from the uninterrupted run's (the xfail test below).
    """
    ref, got, kills = training_runs["ref"], training_runs["got"], training_runs["kills"]
    steps_per_epoch = ref["global_step"] // TRAIN_EPOCHS
    previous = -1
    for i, k in enumerate(kills):
        assert k["done"] + 1 >= k["epoch"] >= k["done"] >= previous, (i, kills)  # none lost
        if i == 1:  # killed inside a checkpoint write: last.ckpt is the one before
            assert k["epoch"] == k["done"], kills
            assert k["orphans"], "the kill missed the checkpoint write"
        previous = k["epoch"]
    assert kills[-1]["epoch"] < TRAIN_EPOCHS - 1, "the last kill came after the last epoch"

    assert (got["epoch"], got["global_step"]) == (ref["epoch"], ref["global_step"])
    assert got["epoch"] == TRAIN_EPOCHS - 1
    assert got["loops"] == ref["loops"]
    (gs,), (rs,) = got["lr_schedulers"], ref["lr_schedulers"]
    for key in ("last_epoch", "_step_count", "_last_lr", "base_lrs"):
        assert gs[key] == rs[key], key
    (go,), (ro,) = got["optimizer_states"], ref["optimizer_states"]
    assert [g["lr"] for g in go["param_groups"]] == [g["lr"] for g in ro["param_groups"]]
    assert {int(s["step"]) for s in go["state"].values()} == {ref["global_step"]}
    assert {int(s["step"]) for s in ro["state"].values()} == {ref["global_step"]}

    def epoch_of(step: int) -> int:
        return (step + 1) // steps_per_epoch - 1

    (ref_val,) = training_runs["ref_val"]
    want = {epoch_of(s): v for s, v in ref_val.items()}
    assert sorted(want) == list(range(TRAIN_EPOCHS))
    launches = training_runs["got_val"]
    assert len(launches) == len(kills) + 1
    first = {epoch_of(s): v for s, v in launches[0].items()}
    for e in range(kills[0]["epoch"] + 1):  # before the first kill: the same run
        assert first[e] == want[e], (e, first, want)
    merged: dict[int, float] = {}
    for i, launch_val in enumerate(launches):
        epochs = sorted(epoch_of(s) for s in launch_val)
        start = 0 if i == 0 else kills[i - 1]["epoch"] + 1
        assert epochs[0] == start, f"launch {i} started at epoch {epochs[0]}, not {start}"
        merged.update({epoch_of(s): v for s, v in launch_val.items()})
    assert sorted(merged) == list(range(TRAIN_EPOCHS))
    one_epoch = max(abs(want[e] - want[e - 1]) for e in range(1, TRAIN_EPOCHS))
    got_val, want_val = training_runs["got_validate"], training_runs["ref_validate"]
    assert np.isfinite(got_val) and abs(got_val - want_val) <= one_epoch, (
        got_val,
        want_val,
        one_epoch,
    )


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="a resumed fit is not bit-identical to an uninterrupted one: seed_everything "
    "re-seeds the global RNG (diffusion noise) at every launch, and the training loader's "
    "generator is re-created with the split seed (DemoDataModule._loader), so epoch k after a "
    "resume draws epoch 0's shuffle; neither RNG state is in the checkpoint",
)
def test_training_resume_gives_the_uninterrupted_weights(training_runs: dict[str, Any]) -> None:
    import torch

    want, got = training_runs["ref"]["state_dict"], training_runs["got"]["state_dict"]
    assert list(got) == list(want)
    different = [k for k in want if not torch.equal(got[k], want[k])]
    assert not different, f"{len(different)} of {len(want)} tensors differ, e.g. {different[:3]}"


def other_filesystem_than(path: Path) -> Path | None:
    """A writable folder on another filesystem than ``path`` (tmpfs /dev/shm), or None."""
    shm = Path("/dev/shm")
    if not shm.is_dir() or not os.access(shm, os.W_OK):
        return None
    return None if os.stat(shm).st_dev == os.stat(path).st_dev else shm


@pytest.mark.slow
def test_training_killed_while_writing_last_ckpt_with_tmpdir_elsewhere_resumes(
    tiny_demo_file: Path, tmp_path: Path, launch: Callable[..., Stage]
) -> None:
    """$TMPDIR on a tmpfs and the run on disk (a common set-up). Lightning's own writer
    moved its temporary file from $TMPDIR over last.ckpt, a copy across filesystems that
    truncates last.ckpt first: a kill then left a checkpoint that did not load. The CLI's
    AtomicCheckpointIO writes beside the target and renames, so the kill below, during the
    write, leaves the previous last.ckpt whole."""
    import shutil
    import tempfile

    shm = other_filesystem_than(tmp_path)
    if shm is None:
        pytest.skip("no second filesystem (/dev/shm) for $TMPDIR here")
    tmpdir = Path(tempfile.mkdtemp(prefix="sir_pyg_fault_", dir=shm))
    try:
        root = tmp_path / "run"
        last = root / "checkpoints" / "last.ckpt"
        env = {**ENV, "TMPDIR": str(tmpdir)}
        stage = launch(train_argv(tiny_demo_file, root), tmp_path, env)
        stage.wait_until(last.is_file, "the first last.ckpt")
        epoch = load_ckpt(last)["epoch"]

        def writing() -> bool:
            return any(last.parent.glob(".last.ckpt.tmp*"))

        stage.wait_until(writing, "last.ckpt being rewritten", poll=0)
        stage.sigkill()
        assert load_ckpt(last)["epoch"] >= epoch  # the previous checkpoint, whole
        launch(train_argv(tiny_demo_file, root), tmp_path, env).finish()
        assert load_ckpt(last)["epoch"] == TRAIN_EPOCHS - 1
        assert not list(last.parent.glob(".*.tmp*"))  # the killed write's file was removed
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


# --- rollouts --------------------------------------------------------------------------------

ROLLOUT_EPISODES, ROLLOUT_HORIZON = 10, 20

#: tests/eval/test_runner.py's kill script: zero actions, 32 × 32 images, 20-step lifts.
_ROLLOUT_SCRIPT = """
import sys
sys.path.insert(0, {agents!r})
from test_runner_agents import ZeroAgent
from sir_pyg.eval.runner import run
if __name__ == "__main__":
    run(ZeroAgent, ["lift_red_cube"], {episodes}, out=sys.argv[1], image_size=32,
        horizons={{"lift_red_cube": {horizon}}}, model="zero", train_seed=0, progress=False)
"""


def jsonl_lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def test_rollouts_killed_three_times_give_the_same_episode_set(
    tmp_path: Path, launch: Callable[..., Stage]
) -> None:
    pytest.importorskip("robosuite")
    from sir_pyg.constants import REC_EPISODE_ID, REC_WALL_TIME
    from sir_pyg.eval.runner import read_jsonl

    rng = random.Random(3)
    script = tmp_path / "rollouts.py"
    script.write_text(
        _ROLLOUT_SCRIPT.format(
            agents=str(ROOT / "tests" / "eval"),
            episodes=ROLLOUT_EPISODES,
            horizon=ROLLOUT_HORIZON,
        )
    )
    ref, out = tmp_path / "ref.jsonl", tmp_path / "killed.jsonl"
    launch([sys.executable, str(script), str(ref)], tmp_path).finish()

    kept: list[dict[str, Any]] = []
    for kill in range(3):
        stage = launch([sys.executable, str(script), str(out)], tmp_path)
        have = jsonl_lines(out)
        more = 1 if kill == 1 else rng.randint(1, 2)
        lines = functools.partial(jsonl_lines, out)
        stage.wait_until(at_least(lines, have + more), f"{more} episode(s)")
        if kill == 1:  # into the write of the next line: the file grows
            stage.wait_until(changes(functools.partial(size_of, out)), "the file growing", poll=0)
        else:  # part of the next episode
            time.sleep(rng.uniform(0.0, 0.3))
        stage.sigkill()
        records = read_jsonl(out)[0]  # every complete line is valid (a cut last one warns)
        assert records[: len(kept)] == kept  # finished episodes stay, untouched
        assert len(records) < ROLLOUT_EPISODES, f"kill {kill} came after the last episode"
        kept = records
    launch([sys.executable, str(script), str(out)], tmp_path).finish()

    want, got = read_jsonl(ref)[0], read_jsonl(out)[0]
    ids = [r[REC_EPISODE_ID] for r in got]
    assert len(ids) == len(set(ids)) == ROLLOUT_EPISODES  # no duplicate, none missing
    assert out.read_bytes().count(b"\n") == ROLLOUT_EPISODES  # no stray line either
    pairs = {(r[REC_EPISODE_ID], r["success"]) for r in got}
    assert pairs == {(r[REC_EPISODE_ID], r["success"]) for r in want}

    def strip(rec: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in rec.items() if k != REC_WALL_TIME}

    # more than the issue asks: each episode's whole record is the uninterrupted run's
    assert {r[REC_EPISODE_ID]: strip(r) for r in got} == {r[REC_EPISODE_ID]: strip(r) for r in want}
