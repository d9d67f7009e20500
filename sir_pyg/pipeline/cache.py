"""Stage 3 of the main job: the scene-graph cache, every training window of the demo file
turned into graphs once (:class:`~sir_pyg.data.window_dataset.DemoWindowDataset`)."""

from __future__ import annotations

from pathlib import Path

from sir_pyg.data.datamodule import DemoDataModule


def build_cache(data: DemoDataModule) -> Path:
    """Build (or find) the scene-graph cache of ``data``'s demo file and settings; returns
    the cache file.

    Idempotent: the cache is keyed on the demo file's fingerprint and every setting that
    changes a graph, so an existing cache of the same inputs is loaded, not rebuilt.
    Resumable in the sense that matters: the cache file appears whole (written to a
    temporary name and renamed) or not at all. The data module keeps the loaded dataset,
    so the ``fit`` that follows does not read the cache again.

    Raises:
        FileNotFoundError: the demo file is missing (run the collection stage first).
    """
    data.setup("fit")
    assert data.dataset is not None  # set by setup
    return data.dataset.cache_file
