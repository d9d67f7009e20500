"""sir_pyg.processes: holding off full garbage collections in long loops."""

from __future__ import annotations

import gc

import pytest

from sir_pyg.processes import no_full_gc


def _full_collections(work) -> int:
    """Automatic oldest-generation collections while ``work()`` runs."""
    seen: list[int] = []

    def callback(phase: str, info: dict) -> None:
        if phase == "stop" and info["generation"] == 2:
            seen.append(1)

    gc.callbacks.append(callback)
    try:
        work()
    finally:
        gc.callbacks.remove(callback)
    return len(seen)


def _churn() -> None:
    """Many short-lived container objects, held in batches (as a loop over frames does):
    they survive young collections and push the collector towards a full one (which
    waits for a quarter of the process's long-lived objects: scaled to their number)."""
    batch: list[dict] = []
    for i in range(max(300_000, 2 * len(gc.get_objects()))):
        batch.append({"i": [i]})
        if len(batch) > 5_000:
            batch = []


@pytest.fixture
def collector_on():
    """Automatic collection switched on for the test (and back off if it was off)."""
    was_on = gc.isenabled()
    gc.enable()
    yield
    if not was_on:
        gc.disable()


def test_no_full_collection_inside_and_as_usual_outside(collector_on):
    before = gc.get_threshold()
    with no_full_gc():
        inside = _full_collections(_churn)
        assert gc.get_threshold()[:2] == before[:2]  # young generations untouched
    assert gc.get_threshold() == before
    assert inside == 0
    assert _full_collections(_churn) > 0  # the same loop without it does trigger them


def test_cycles_are_still_collected_once_it_has_left():
    class Node:
        """A member of a reference cycle."""

    with no_full_gc():
        a, b = Node(), Node()
        a.other, b.other = b, a
        ids = {id(a), id(b)}
        del a, b
    gc.collect()
    assert not ids & {id(o) for o in gc.get_objects() if isinstance(o, Node)}


def test_nested_and_restored_on_error():
    before = gc.get_threshold()
    with pytest.raises(RuntimeError, match="boom"), no_full_gc():
        with no_full_gc():
            assert gc.get_threshold()[2] > before[2]
        assert gc.get_threshold()[2] > before[2]  # the outer block still holds it
        raise RuntimeError("boom")
    assert gc.get_threshold() == before
