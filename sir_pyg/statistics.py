"""Intervals for success rates and paired comparisons between models.

Layer 0 of the package: numpy and the standard library only.

* :func:`wilson_interval` — the Wilson score interval of ``k`` successes in ``n`` episodes.
  With ``p̂ = k / n`` and ``z = Φ⁻¹((1 + level) / 2)`` (1.96 at 95 %)::

      centre = (p̂ + z² / (2n)) / (1 + z² / n)
      half   = z / (1 + z² / n) · √(p̂ (1 − p̂) / n + z² / (4n²))
      [low, high] = [centre − half, centre + half]

  It is the set of rates a score test at ``1 − level`` does not reject. The normal
  approximation ``p̂ ± z √(p̂ (1 − p̂) / n)`` is not used: it leaves [0, 1] near 0 % and
  100 %, and has zero width there (3 of 3 gives [100, 100] %), so it claims certainty
  from a handful of episodes. Wilson stays inside [0, 1] and keeps a width that reflects
  ``n`` at 0 % and 100 % (0 of 10 gives [0, 27.8] %). ``n = 0`` gives the estimate NaN
  and the interval [0, 1]: nothing is known.
* :func:`pooled_wilson` — Wilson on the counts pooled over training seeds
  (``Σ k_s`` successes in ``Σ n_s`` episodes).
* :func:`bootstrap_rate` — a two-level percentile bootstrap that lets the seeds differ:
  each of ``R`` resamples draws ``S`` seeds with replacement out of the ``S`` seeds, then,
  for every drawn seed ``s``, its ``n_s`` episodes with replacement; the statistic is the
  mean over the drawn seeds of their rates, and the interval is its
  ``(1 − level) / 2`` and ``(1 + level) / 2`` quantiles over the resamples. The estimate is
  the mean over seeds of each seed's rate. Drawing ``n_s`` episodes with replacement out of
  ``n_s`` with ``k_s`` successes gives ``Binomial(n_s, k_s / n_s)`` successes, which is how
  they are drawn: ``O(R · S)`` work whatever the number of episodes.
* :func:`paired_difference` — ``rate(a) − rate(b)`` over the episodes both models ran
  (the same task, evaluation seed and distractor count, identified by a key). Each pair
  gives ``d = a − b ∈ {−1, 0, +1}``; pairs are resampled with replacement, or, with a
  ``cluster`` function (e.g. key → training seed), clusters first and then pairs within
  each drawn cluster. Resampling ``m`` pairs of a cluster with ``m₊`` pairs of ``+1`` and
  ``m₋`` of ``−1`` gives counts ``Multinomial(m; m₊/m, m₋/m, rest)``, drawn as
  ``plus ~ Binomial(m, m₊/m)``, ``minus ~ Binomial(m − plus, m₋ / (m − m₊))``; the
  statistic is the mean over the drawn clusters of ``(plus − minus) / m``. The estimate is
  the mean over clusters of each cluster's mean ``d`` (over all pairs without clusters).
  Pairing removes the variation the two models share (easy and hard episodes), so the
  interval of the difference is narrower than one built from two independent rates.

Every bootstrap is deterministic for a given ``seed`` (numpy's ``default_rng``).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any, TypeVar

import numpy as np

__all__ = [
    "Interval",
    "PairedDifference",
    "bootstrap_rate",
    "paired_difference",
    "pooled_wilson",
    "wilson_interval",
]

_MINUS = "\u2212"  # the minus sign of the printed differences

#: The episode keys of :func:`paired_difference` (a type variable: ``Mapping`` is invariant
#: in its keys, so ``dict[tuple[str, int], bool]`` is no ``Mapping[Hashable, bool]``).
_Key = TypeVar("_Key", bound=Hashable)


@dataclass(frozen=True)
class Interval:
    """An estimate with its confidence interval.

    Attributes:
        estimate: a proportion in [0, 1] (or a difference of two in [−1, 1]); NaN when
            ``n == 0``.
        low: lower end of the interval.
        high: upper end of the interval.
        n: episodes (or pairs) behind it.
        level: confidence level. (default: ``0.95``)
        method: how it was computed: ``"wilson"`` or ``"bootstrap"``.
            (default: ``"wilson"``)
    """

    estimate: float
    low: float
    high: float
    n: int
    level: float = 0.95
    method: str = "wilson"

    def contains(self, value: float) -> bool:
        """Whether ``low <= value <= high`` (ends included)."""
        return bool(self.low <= value <= self.high)

    @property
    def width(self) -> float:
        """``high − low``."""
        return self.high - self.low

    def format(self, percent: bool = True, decimals: int = 1) -> str:
        """``"62.5 [40.9, 80.0] (n=16)"``; ``"– [0.0, 100.0] (n=0)"`` without episodes.

        Args:
            percent: print percent (default: ``True``) instead of fractions.
            decimals: digits after the point. (default: ``1``)
        """
        scale = 100.0 if percent else 1.0
        est = "–" if math.isnan(self.estimate) else f"{scale * self.estimate:.{decimals}f}"
        return (
            f"{est} [{scale * self.low:.{decimals}f}, {scale * self.high:.{decimals}f}] "
            f"(n={self.n})"
        )

    def to_dict(self) -> dict[str, Any]:
        """The fields; a NaN estimate becomes ``None`` (JSON has no NaN)."""
        return {
            "estimate": None if math.isnan(self.estimate) else self.estimate,
            "low": self.low,
            "high": self.high,
            "n": self.n,
            "level": self.level,
            "method": self.method,
        }


def _check_level(level: float) -> float:
    if isinstance(level, bool) or not isinstance(level, (int, float, np.floating)):
        raise ValueError(f"level must be a number in (0, 1), got {level!r}")
    if not 0.0 < float(level) < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    return float(level)


def _check_count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return int(value)


def _check_resamples(resamples: Any) -> int:
    if isinstance(resamples, bool) or not isinstance(resamples, (int, np.integer)):
        raise ValueError(f"resamples must be an integer >= 1, got {resamples!r}")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples!r}")
    return int(resamples)


def _z(level: float) -> float:
    return NormalDist().inv_cdf(0.5 + level / 2.0)


def wilson_interval(successes: int, n: int, level: float = 0.95) -> Interval:
    """The Wilson score interval of ``successes`` in ``n`` episodes (formula: module doc).

    Args:
        successes: successful episodes, ``0 <= successes <= n``.
        n: episodes, ``>= 0``.
        level: confidence level in (0, 1). (default: ``0.95``)

    Returns:
        ``Interval(k / n, low, high, n, level, "wilson")``; with ``n == 0`` the estimate
        is NaN and the interval [0, 1]. ``low`` is exactly 0 when ``successes == 0`` and
        ``high`` exactly 1 when ``successes == n``.

    Raises:
        ValueError: ``successes`` or ``n`` negative or not an integer, ``successes > n``,
            ``level`` not in (0, 1).
    """
    k = _check_count("successes", successes)
    n = _check_count("n", n)
    level = _check_level(level)
    if k > n:
        raise ValueError(f"successes must be <= n, got successes={k} > n={n}")
    if n == 0:
        return Interval(math.nan, 0.0, 1.0, 0, level, "wilson")
    z = _z(level)
    p = k / n
    z2n = z * z / n
    centre = (p + z2n / 2.0) / (1.0 + z2n)
    half = z / (1.0 + z2n) * math.sqrt(p * (1.0 - p) / n + z2n / (4.0 * n))
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return Interval(p, low, high, n, level, "wilson")


def pooled_wilson(per_seed: Mapping[Any, tuple[int, int]], level: float = 0.95) -> Interval:
    """Wilson on the episodes of all seeds pooled: ``Σ successes`` in ``Σ episodes``.

    Args:
        per_seed: training seed → ``(successes, episodes)``.
        level: confidence level in (0, 1). (default: ``0.95``)

    Returns:
        :func:`wilson_interval` of the sums (NaN estimate when every seed has 0 episodes).

    Raises:
        ValueError: ``per_seed`` is empty, a seed's counts are not two integers with
            ``0 <= successes <= episodes`` (the message names the seed), ``level`` not in
            (0, 1).
    """
    if not per_seed:
        raise ValueError("per_seed is empty: no seed to pool")
    total_k = total_n = 0
    for s, counts in per_seed.items():
        try:
            k_raw, n_raw = counts
        except (TypeError, ValueError):
            raise ValueError(
                f"per_seed[{s!r}] must be (successes, episodes), got {counts!r}"
            ) from None
        k = _check_count(f"per_seed[{s!r}] successes", k_raw)
        n = _check_count(f"per_seed[{s!r}] episodes", n_raw)
        if k > n:
            raise ValueError(f"per_seed[{s!r}]: successes {k} > episodes {n}")
        total_k += k
        total_n += n
    return wilson_interval(total_k, total_n, level)


def _outcomes(name: str, values: Any) -> np.ndarray:
    """``values`` (booleans or 0/1) as an int64 array; ValueError naming ``name``."""
    arr = np.asarray(list(values))
    if arr.size and (arr.ndim != 1 or not np.isin(arr, (0, 1)).all()):
        raise ValueError(f"{name} must be a sequence of booleans (or 0/1), got {values!r}")
    return arr.astype(np.int64)


def _percentiles(stats: np.ndarray, level: float) -> tuple[float, float]:
    low, high = np.quantile(stats, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(low), float(high)


def bootstrap_rate(
    per_seed: Mapping[Any, Sequence[bool]],
    level: float = 0.95,
    resamples: int = 10_000,
    seed: int = 0,
) -> Interval:
    """Two-level percentile bootstrap of the success rate: seeds, then episodes in each.

    Args:
        per_seed: training seed → the outcomes of its episodes (``True`` = success).
        level: confidence level in (0, 1). (default: ``0.95``)
        resamples: bootstrap resamples, ``>= 1``. (default: ``10_000``)
        seed: seed of the resampling. (default: ``0``)

    Returns:
        ``Interval(mean over seeds of each seed's rate, low, high, total episodes, level,
        "bootstrap")``.

    Raises:
        ValueError: ``per_seed`` empty, a seed without episodes or with an outcome that
            is not a boolean (the message names the seed), ``level`` not in (0, 1),
            ``resamples < 1``.
    """
    level = _check_level(level)
    resamples = _check_resamples(resamples)
    if not per_seed:
        raise ValueError("per_seed is empty: no seed to resample")
    k_list, n_list = [], []
    for s, outcomes in per_seed.items():
        arr = _outcomes(f"per_seed[{s!r}]", outcomes)
        if arr.size == 0:
            raise ValueError(f"per_seed[{s!r}] has no episodes: a seed needs at least one")
        k_list.append(int(arr.sum()))
        n_list.append(int(arr.size))
    k, n = np.asarray(k_list), np.asarray(n_list)
    rate = k / n
    rng = np.random.default_rng(seed)
    drawn = rng.integers(0, len(n), size=(resamples, len(n)))
    successes = rng.binomial(n[drawn], rate[drawn])
    stats = (successes / n[drawn]).mean(axis=1)
    low, high = _percentiles(stats, level)
    return Interval(float(rate.mean()), low, high, int(n.sum()), level, "bootstrap")


@dataclass(frozen=True)
class PairedDifference:
    """``rate(a) − rate(b)`` over the episodes both models ran.

    Attributes:
        a: name of the first model.
        b: name of the second model.
        interval: estimate and interval of the difference (in [−1, 1]); ``n`` is the
            number of pairs.
        clusters: clusters the bootstrap resampled first, ``None`` without clusters.
            (default: ``None``)
    """

    a: str
    b: str
    interval: Interval
    clusters: int | None = None

    def distinguishable(self) -> bool:
        """``False`` when the interval contains 0 (the models may be equally good)."""
        return not self.interval.contains(0.0)

    def text(self, decimals: int = 1) -> str:
        """``"SIR − FC-Graph: +12.5 pp [−3.1, +28.0] (n=48 pairs)"`` in percentage points;
        ``"; not distinguishable at this N"`` appended when the interval contains 0.

        Args:
            decimals: digits after the point. (default: ``1``)
        """
        iv = self.interval
        pairs = "pair" if iv.n == 1 else "pairs"
        out = (
            f"{self.a} {_MINUS} {self.b}: {_signed(iv.estimate, decimals)} pp "
            f"[{_signed(iv.low, decimals)}, {_signed(iv.high, decimals)}] (n={iv.n} {pairs})"
        )
        if not self.distinguishable():
            out += "; not distinguishable at this N"
        return out

    def to_dict(self) -> dict[str, Any]:
        """Names, the interval's fields (fractions) and whether 0 is outside it."""
        return {
            "a": self.a,
            "b": self.b,
            "estimate": self.interval.estimate,
            "low": self.interval.low,
            "high": self.interval.high,
            "n_pairs": self.interval.n,
            "clusters": self.clusters,
            "level": self.interval.level,
            "method": self.interval.method,
            "distinguishable": self.distinguishable(),
        }


def _signed(fraction: float, decimals: int) -> str:
    """A difference in percentage points with its sign: ``+12.5``, ``−3.1``, ``0.0``."""
    value = round(100.0 * fraction, decimals)
    if value == 0:
        return f"{0.0:.{decimals}f}"
    return f"{'+' if value > 0 else _MINUS}{abs(value):.{decimals}f}"


def _success(model: str, key: Hashable, value: Any) -> int:
    if isinstance(value, (bool, np.bool_)) or (
        isinstance(value, (int, np.integer)) and value in (0, 1)
    ):
        return int(value)
    raise ValueError(f"model {model!r}: episode {key!r} has success {value!r}, not a boolean")


def paired_difference(
    a: Mapping[_Key, bool],
    b: Mapping[_Key, bool],
    *,
    name_a: str,
    name_b: str,
    level: float = 0.95,
    resamples: int = 10_000,
    seed: int = 0,
    cluster: Callable[[_Key], Hashable] | None = None,
) -> PairedDifference:
    """``rate(a) − rate(b)`` on the episodes both ran, with a paired bootstrap interval.

    Args:
        a: episode key (e.g. ``(task, evaluation seed, distractors, training seed)``) →
            success, of model ``name_a``.
        b: the same for model ``name_b``. Only keys present in both count.
        name_a: name of ``a``'s model (in the text and the errors).
        name_b: name of ``b``'s model.
        level: confidence level in (0, 1). (default: ``0.95``)
        resamples: bootstrap resamples, ``>= 1``. (default: ``10_000``)
        seed: seed of the resampling. (default: ``0``)
        cluster: key → cluster (e.g. the training seed): resample clusters, then pairs
            within each drawn cluster. (default: ``None``, pairs only)

    Returns:
        The :class:`PairedDifference`; the same inputs and ``seed`` give the same result
        whatever the keys' order.

    Raises:
        ValueError: no key is shared (the message names both models and their counts),
            a success that is not a boolean, ``level`` not in (0, 1), ``resamples < 1``.
    """
    level = _check_level(level)
    resamples = _check_resamples(resamples)
    # sorted by repr: an order of any hashable keys that does not depend on the mappings'
    # insertion order nor on the process's string hashing
    shared = sorted((k for k in a if k in b), key=repr)
    if not shared:
        raise ValueError(
            f"models {name_a!r} ({len(a)} episodes) and {name_b!r} ({len(b)} episodes) "
            "share no episode key: nothing to pair"
        )
    groups: dict[Hashable, list[int]] = defaultdict(list)
    for key in shared:
        d = _success(name_a, key, a[key]) - _success(name_b, key, b[key])
        groups[cluster(key) if cluster is not None else None].append(d)
    ordered = [np.asarray(groups[c]) for c in sorted(groups, key=repr)]
    m = np.asarray([len(g) for g in ordered])
    plus = np.asarray([int((g == 1).sum()) for g in ordered])
    minus = np.asarray([int((g == -1).sum()) for g in ordered])
    estimate = float(((plus - minus) / m).mean())
    rng = np.random.default_rng(seed)
    if cluster is None:
        drawn = np.zeros((resamples, 1), dtype=np.int64)
    else:
        drawn = rng.integers(0, len(m), size=(resamples, len(m)))
    md, pd, nd = m[drawn], plus[drawn], minus[drawn]
    up = rng.binomial(md, pd / md)
    rest = md - pd
    q_down = np.divide(nd, rest, out=np.zeros(nd.shape, dtype=np.float64), where=rest > 0)
    down = rng.binomial(md - up, q_down)
    stats = ((up - down) / md).mean(axis=1)
    low, high = _percentiles(stats, level)
    interval = Interval(estimate, low, high, len(shared), level, "bootstrap")
    return PairedDifference(name_a, name_b, interval, clusters=None if cluster is None else len(m))
