"""Label vocabulary: instance names → label classes for the one-hot node modality."""

from __future__ import annotations

from collections.abc import Mapping, Sequence


class LabelVocabulary:
    """Maps instance names to label indices.

    An instance name is looked up first in :obj:`aliases` (instance name → label name, e.g.
    ``{"cube_red": "cube"}``), then used as the label name itself. A name that matches no
    label is an error unless :obj:`other` names the catch-all class that unknown names map
    to explicitly.

    Args:
        labels: the label names, in one-hot order (no duplicates).
        aliases: instance name → label name. (default: ``{}``)
        other: label name for unknown instances; must be in :obj:`labels`. (default:
            ``None`` = unknown names raise)
    """

    def __init__(
        self,
        labels: Sequence[str],
        aliases: Mapping[str, str] | None = None,
        other: str | None = None,
    ) -> None:
        labels = list(labels)
        if not labels:
            raise ValueError("`labels` must name at least one label")
        dupes = sorted({name for name in labels if labels.count(name) > 1})
        if dupes:
            raise ValueError(f"`labels` has duplicates: {dupes}")
        self.labels = tuple(labels)
        self._index = {name: i for i, name in enumerate(labels)}
        self.aliases = dict(aliases or {})
        bad = sorted({v for v in self.aliases.values() if v not in self._index})
        if bad:
            raise ValueError(f"`aliases` map to labels not in the vocabulary: {bad}")
        if other is not None and other not in self._index:
            raise ValueError(f"`other` label {other!r} is not in `labels`")
        self.other = other

    def __len__(self) -> int:
        return len(self.labels)

    def index(self, name: str) -> int:
        """Label index of instance ``name``; raises ``KeyError`` naming it if unknown."""
        label = self.aliases.get(name, name)
        if label in self._index:
            return self._index[label]
        if self.other is not None:
            return self._index[self.other]
        raise KeyError(
            f"instance {name!r} has no label in the vocabulary ({len(self)} labels); add it, "
            f"alias it, or set `other` to map unknown names to a catch-all label"
        )

    def indices(self, names: Sequence[str]) -> list[int]:
        return [self.index(n) for n in names]

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({len(self)} labels, other={self.other!r})"
