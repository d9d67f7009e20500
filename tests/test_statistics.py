"""sir_pyg.statistics: Wilson intervals, the two-level bootstrap, paired differences."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import pytest

from sir_pyg.statistics import (
    Interval,
    PairedDifference,
    bootstrap_rate,
    paired_difference,
    pooled_wilson,
    wilson_interval,
)

stats = pytest.importorskip("scipy.stats")


# --- Wilson -------------------------------------------------------------------------------
@pytest.mark.parametrize("level", [0.8, 0.95, 0.99])
def test_wilson_matches_scipy_over_a_grid(level: float) -> None:
    for n in (1, 2, 3, 5, 10, 16, 48, 200):
        for k in sorted({0, 1, n // 3, n // 2, n - 1, n}):
            ours = wilson_interval(k, n, level)
            ref = stats.binomtest(k, n).proportion_ci(confidence_level=level, method="wilson")
            assert ours.low == pytest.approx(ref.low, abs=1e-12), (k, n, level)
            assert ours.high == pytest.approx(ref.high, abs=1e-12), (k, n, level)
            assert ours.estimate == k / n and ours.n == n and ours.level == level
            assert 0.0 <= ours.low <= ours.estimate <= ours.high <= 1.0
            assert ours.method == "wilson"


def test_wilson_ends_are_exact_and_the_width_shrinks_with_n() -> None:
    none, every = wilson_interval(0, 10), wilson_interval(10, 10)
    assert none.low == 0.0 and none.high > 0.2  # 0/10 is not "certainly 0 %"
    assert every.high == 1.0 and every.low < 0.8
    assert none.high == pytest.approx(1.0 - every.low)  # symmetric in k <-> n - k
    widths = [wilson_interval(n // 2, n).width for n in (4, 16, 64, 256)]
    assert widths == sorted(widths, reverse=True) and widths[-1] < 0.13
    assert wilson_interval(8, 16, 0.99).width > wilson_interval(8, 16, 0.8).width


def test_wilson_without_episodes_is_nan_in_zero_one() -> None:
    iv = wilson_interval(0, 0)
    assert math.isnan(iv.estimate) and (iv.low, iv.high, iv.n) == (0.0, 1.0, 0)
    assert iv.format() == "– [0.0, 100.0] (n=0)"
    assert iv.to_dict()["estimate"] is None


def test_interval_format_contains_and_dict() -> None:
    iv = Interval(0.625, 0.409, 0.8, 16)
    assert iv.format() == "62.5 [40.9, 80.0] (n=16)"
    assert iv.format(percent=False, decimals=3) == "0.625 [0.409, 0.800] (n=16)"
    assert iv.contains(0.409) and iv.contains(0.8) and iv.contains(0.5)
    assert not iv.contains(0.3) and not iv.contains(math.nan)
    assert iv.to_dict() == {
        "estimate": 0.625,
        "low": 0.409,
        "high": 0.8,
        "n": 16,
        "level": 0.95,
        "method": "wilson",
    }


def test_pooled_wilson_is_wilson_on_the_sums() -> None:
    per_seed = {0: (3, 4), 1: (1, 4), "none": (5, 8)}
    assert pooled_wilson(per_seed) == wilson_interval(9, 16)
    assert pooled_wilson(per_seed, level=0.9) == wilson_interval(9, 16, 0.9)
    assert pooled_wilson({0: (0, 0), 1: (2, 2)}) == wilson_interval(2, 2)
    assert math.isnan(pooled_wilson({0: (0, 0)}).estimate)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: wilson_interval(5, 4), r"successes must be <= n, got successes=5 > n=4"),
        (lambda: wilson_interval(-1, 4), r"successes must be >= 0, got -1"),
        (lambda: wilson_interval(1, -2), r"n must be >= 0, got -2"),
        (lambda: wilson_interval(1.5, 4), r"successes must be an integer >= 0, got 1\.5"),  # type: ignore[arg-type]
        (lambda: wilson_interval(True, 4), r"successes must be an integer"),
        (lambda: wilson_interval(1, 4, level=1.0), r"level must be in \(0, 1\), got 1\.0"),
        (lambda: wilson_interval(1, 4, level=0), r"level must be in \(0, 1\), got 0"),
        (lambda: wilson_interval(1, 4, level="x"), r"level must be a number in \(0, 1\)"),  # type: ignore[arg-type]
        (lambda: pooled_wilson({}), r"per_seed is empty"),
        (lambda: pooled_wilson({7: (3, 2)}), r"per_seed\[7\]: successes 3 > episodes 2"),
        (lambda: pooled_wilson({7: (3,)}), r"per_seed\[7\] must be \(successes, episodes\)"),  # type: ignore[dict-item]
        (lambda: pooled_wilson({7: (1, -1)}), r"per_seed\[7\] episodes must be >= 0"),
        (lambda: bootstrap_rate({}), r"per_seed is empty"),
        (lambda: bootstrap_rate({3: []}), r"per_seed\[3\] has no episodes"),
        (lambda: bootstrap_rate({3: [True, 2]}), r"per_seed\[3\] must be a sequence of booleans"),  # type: ignore[list-item]
        (lambda: bootstrap_rate({3: [True]}, resamples=0), r"resamples must be >= 1, got 0"),
        (lambda: bootstrap_rate({3: [True]}, level=1.5), r"level must be in \(0, 1\), got 1\.5"),
    ],
)
def test_bad_input_names_the_argument(call: Callable[[], object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


# --- two-level bootstrap ------------------------------------------------------------------
def _seeds(rates: dict[int, float], n: int) -> dict[int, list[bool]]:
    """Seed -> n outcomes with round(rate * n) successes (spread over the episodes)."""
    return {s: [i < round(r * n) for i in range(n)] for s, r in rates.items()}


def test_bootstrap_is_deterministic_and_contains_the_estimate() -> None:
    per_seed = _seeds({0: 0.75, 1: 0.25, 2: 0.5}, 8)
    iv = bootstrap_rate(per_seed, seed=3)
    assert iv == bootstrap_rate(per_seed, seed=3)
    # another seed gives other draws (few resamples: the discrete quantiles then move)
    few = [bootstrap_rate(per_seed, resamples=50, seed=s) for s in range(5)]
    assert len({(x.low, x.high) for x in few}) > 1
    assert iv.estimate == pytest.approx(0.5) and iv.n == 24 and iv.method == "bootstrap"
    assert iv.low < iv.estimate < iv.high and iv.low >= 0.0 and iv.high <= 1.0
    assert bootstrap_rate(per_seed, level=0.8).width < bootstrap_rate(per_seed).width


def test_bootstrap_estimate_is_the_mean_over_seeds_not_the_pooled_rate() -> None:
    iv = bootstrap_rate({0: [True, True], 1: [False] * 6 + [True] * 2})
    assert iv.estimate == pytest.approx((1.0 + 0.25) / 2)  # pooled would be 4 / 10


def test_bootstrap_narrows_as_episodes_and_seeds_grow() -> None:
    widths = [bootstrap_rate(_seeds({0: 0.5, 1: 0.5}, n)).width for n in (4, 16, 64, 256)]
    assert widths == sorted(widths, reverse=True) and widths[-1] < 0.5 * widths[0]
    few = bootstrap_rate(_seeds(dict.fromkeys(range(2), 0.5), 16)).width
    many = bootstrap_rate(_seeds(dict.fromkeys(range(16), 0.5), 16)).width
    assert many < few


def test_bootstrap_of_one_seed_with_every_success_is_one() -> None:
    iv = bootstrap_rate({0: [True] * 5})
    assert (iv.estimate, iv.low, iv.high) == (1.0, 1.0, 1.0)
    iv = bootstrap_rate({0: [False] * 3, 1: [False] * 7})
    assert (iv.estimate, iv.low, iv.high) == (0.0, 0.0, 0.0)


def test_bootstrap_takes_the_seeds_spread_into_account() -> None:
    """Seeds that disagree widen the interval beyond what their pooled episodes give."""
    agree = bootstrap_rate(_seeds({0: 0.5, 1: 0.5, 2: 0.5, 3: 0.5}, 32))
    disagree = bootstrap_rate(_seeds({0: 0.0, 1: 1.0, 2: 0.0, 3: 1.0}, 32))
    assert agree.estimate == disagree.estimate == 0.5
    assert disagree.width > 2 * agree.width


def _reference_same_draws(per_seed: dict[int, list[bool]], level: float, resamples: int, seed: int):
    """A loop over resamples and seeds consuming the generator as the vectorised code."""
    n = np.array([len(v) for v in per_seed.values()])
    k = np.array([sum(v) for v in per_seed.values()])
    rng = np.random.default_rng(seed)
    drawn = rng.integers(0, len(n), size=(resamples, len(n)))
    out = []
    for r in range(resamples):
        rates = []
        for j in range(len(n)):
            s = drawn[r, j]
            rates.append(rng.binomial(int(n[s]), float(k[s] / n[s])) / n[s])
        out.append(sum(rates) / len(rates))
    return np.quantile(out, [(1 - level) / 2, (1 + level) / 2])


def _index_resampling(groups: list[np.ndarray], resamples: int, seed: int, clustered: bool):
    """The literal definition with index draws: ``resamples`` times, draw the groups (seeds or
    clusters) with replacement, then each drawn group's items by index with replacement;
    the statistic is the mean over the drawn groups of their items' mean."""
    rng = np.random.default_rng(seed)
    S = len(groups)
    R = resamples
    drawn = rng.integers(0, S, size=(R, S)) if clustered else np.tile(np.arange(S), (R, 1))
    means = np.zeros((R, S))
    for j in range(S):
        for s, x in enumerate(groups):
            resampled = x[rng.integers(0, len(x), size=(R, len(x)))].mean(axis=1)
            means[:, j] = np.where(drawn[:, j] == s, resampled, means[:, j])
    return means.mean(axis=1)


def _reference_episode_loop(
    per_seed: dict[int, list[bool]], level: float, resamples: int, seed: int
):
    groups = [np.asarray(v, dtype=float) for v in per_seed.values()]
    out = _index_resampling(groups, resamples, seed, clustered=True)
    return np.quantile(out, [(1 - level) / 2, (1 + level) / 2])


def test_bootstrap_agrees_with_slow_reference_loops() -> None:
    per_seed = {0: [True, False, True, True, False], 1: [False] * 4 + [True], 2: [True] * 6}
    iv = bootstrap_rate(per_seed, level=0.9, resamples=300, seed=11)
    low, high = _reference_same_draws(per_seed, 0.9, 300, 11)
    assert (iv.low, iv.high) == (pytest.approx(low, abs=1e-12), pytest.approx(high, abs=1e-12))
    # the binomial draw has the distribution of resampled episodes: the literal loop agrees
    big = bootstrap_rate(per_seed, resamples=20_000, seed=1)
    low, high = _reference_episode_loop(per_seed, 0.95, 20_000, 2)
    assert big.low == pytest.approx(low, abs=0.03) and big.high == pytest.approx(high, abs=0.03)


def test_bootstrap_of_one_seed_agrees_with_scipy() -> None:
    outcomes = [True] * 23 + [False] * 17
    iv = bootstrap_rate({0: outcomes}, resamples=20_000)
    ref = stats.bootstrap(
        (np.asarray(outcomes, dtype=float),),
        np.mean,
        confidence_level=0.95,
        n_resamples=20_000,
        method="percentile",
        random_state=np.random.default_rng(5),
    ).confidence_interval
    assert iv.estimate == pytest.approx(23 / 40)
    assert iv.low == pytest.approx(ref.low, abs=0.02)
    assert iv.high == pytest.approx(ref.high, abs=0.02)


def test_bootstrap_is_fast() -> None:
    per_seed = _seeds({s: 0.3 + 0.1 * s for s in range(5)}, 200)
    start = time.perf_counter()
    bootstrap_rate(per_seed, resamples=10_000)
    assert time.perf_counter() - start < 1.0


# --- paired differences -------------------------------------------------------------------
def _episodes(rate: float, n: int, offset: int = 0) -> dict[tuple[str, int], bool]:
    return {("lift", i): (i + offset) % n < round(rate * n) for i in range(n)}


def test_identical_models_differ_by_zero_and_are_not_distinguishable() -> None:
    a = _episodes(0.5, 40)
    d = paired_difference(a, dict(a), name_a="SIR", name_b="FC-Graph")
    assert isinstance(d, PairedDifference)
    iv = d.interval
    assert (iv.estimate, iv.low, iv.high, iv.n) == (0.0, 0.0, 0.0, 40)
    assert not d.distinguishable()
    assert d.text() == (
        "SIR − FC-Graph: 0.0 pp [0.0, 0.0] (n=40 pairs); not distinguishable at this N"
    )
    assert d.to_dict()["distinguishable"] is False and d.to_dict()["n_pairs"] == 40


def test_a_clear_difference_is_distinguishable_with_its_sign() -> None:
    a, b = _episodes(0.9, 60), _episodes(0.2, 60)
    d = paired_difference(a, b, name_a="SIR", name_b="FC-Graph")
    assert d.interval.estimate == pytest.approx(0.7)
    assert 0.0 < d.interval.low < d.interval.estimate < d.interval.high
    assert d.distinguishable() and "not distinguishable" not in d.text()
    assert d.text().startswith("SIR − FC-Graph: +70.0 pp [+")
    r = paired_difference(b, a, name_a="FC-Graph", name_b="SIR")
    assert r.interval.estimate == pytest.approx(-0.7) and r.interval.high < 0.0
    assert r.distinguishable() and r.text().startswith("FC-Graph − SIR: −70.0 pp [−")


def test_a_small_difference_on_few_pairs_is_not_distinguishable() -> None:
    a, b = _episodes(0.6, 10), _episodes(0.5, 10)
    d = paired_difference(a, b, name_a="SIR", name_b="FC-Graph")
    assert d.interval.estimate == pytest.approx(0.1) and d.interval.contains(0.0)
    assert d.text().endswith("(n=10 pairs); not distinguishable at this N")


def test_pairing_is_tighter_than_independent_rates() -> None:
    """b succeeds on a's successes and a few more: the paired interval is narrow."""
    a = _episodes(0.5, 100)
    b = {k: v or k[1] in (50, 51, 52, 53, 54) for k, v in a.items()}
    d = paired_difference(b, a, name_a="b", name_b="a")
    assert d.interval.estimate == pytest.approx(0.05) and d.distinguishable()
    wa, wb = wilson_interval(50, 100), wilson_interval(55, 100)
    assert d.interval.width < 0.5 * (wa.width + wb.width) / 2


def test_keys_are_matched_and_unshared_keys_ignored() -> None:
    a = {"x": True, "y": True, "only_a": False}
    b = {"y": False, "x": True, "only_b": True, "also_b": True}
    d = paired_difference(a, b, name_a="A", name_b="B")
    assert d.interval.n == 2 and d.interval.estimate == pytest.approx(0.5)
    # the keys' order does not change the result
    rev = paired_difference(dict(reversed(a.items())), b, name_a="A", name_b="B")
    assert rev == d
    with pytest.raises(ValueError, match=r"models 'A' \(1 episodes\) and 'B' \(2 episodes\) share"):
        paired_difference({"p": True}, {"q": True, "r": False}, name_a="A", name_b="B")


def test_paired_is_deterministic_for_a_seed() -> None:
    a, b = _episodes(0.6, 30), _episodes(0.4, 30, offset=7)
    d1 = paired_difference(a, b, name_a="A", name_b="B", seed=5)
    assert d1 == paired_difference(a, b, name_a="A", name_b="B", seed=5)
    assert d1 != paired_difference(a, b, name_a="A", name_b="B", seed=6)


def _reference_pairs(
    diffs: list[list[int]], level: float, resamples: int, seed: int, clustered: bool
):
    groups = [np.asarray(g, dtype=float) for g in diffs]
    out = _index_resampling(groups, resamples, seed, clustered)
    return np.quantile(out, [(1 - level) / 2, (1 + level) / 2])


@pytest.mark.parametrize("clustered", [False, True])
def test_paired_agrees_with_a_literal_resampling_loop(clustered: bool) -> None:
    rng = np.random.default_rng(0)
    a = {(s, i): bool(rng.random() < 0.3 + 0.2 * s) for s in range(3) for i in range(20)}
    b = {(s, i): bool(rng.random() < 0.4) for s in range(3) for i in range(20)}
    cluster = (lambda k: k[0]) if clustered else None
    d = paired_difference(a, b, name_a="A", name_b="B", resamples=20_000, cluster=cluster)
    keys = sorted(a)
    diffs = [[int(a[k]) - int(b[k]) for k in keys if k[0] == s] for s in range(3)]
    if not clustered:
        diffs = [[x for g in diffs for x in g]]
    low, high = _reference_pairs(diffs, 0.95, 20_000, 1, clustered)
    assert d.interval.estimate == pytest.approx(np.mean([np.mean(g) for g in diffs]))
    assert d.interval.low == pytest.approx(low, abs=0.03)
    assert d.interval.high == pytest.approx(high, abs=0.03)
    assert d.clusters == (3 if clustered else None)


def test_clusters_that_disagree_widen_the_interval() -> None:
    # seed 0: A always better, seed 1: B always better, seed 2/3 likewise
    a = {(s, i): s % 2 == 0 for s in range(4) for i in range(25)}
    b = {(s, i): s % 2 == 1 for s in range(4) for i in range(25)}
    flat = paired_difference(a, b, name_a="A", name_b="B")
    by_seed = paired_difference(a, b, name_a="A", name_b="B", cluster=lambda k: k[0])
    assert flat.interval.estimate == by_seed.interval.estimate == 0.0
    assert by_seed.interval.width > 2 * flat.interval.width


def test_paired_bad_input() -> None:
    with pytest.raises(ValueError, match=r"model 'A': episode 'x' has success 2"):
        paired_difference({"x": 2}, {"x": True}, name_a="A", name_b="B")  # type: ignore[dict-item]
    with pytest.raises(ValueError, match=r"resamples must be >= 1, got 0"):
        paired_difference({"x": True}, {"x": True}, name_a="A", name_b="B", resamples=0)
    with pytest.raises(ValueError, match=r"level must be in \(0, 1\), got 0\.0"):
        paired_difference({"x": True}, {"x": True}, name_a="A", name_b="B", level=0.0)
    with pytest.raises(ValueError, match=r"models 'A' \(0 episodes\) and 'B' \(1 episodes\)"):
        paired_difference({}, {"x": True}, name_a="A", name_b="B")


def test_paired_bootstrap_is_fast() -> None:
    rng = np.random.default_rng(1)
    a = {(s, i): bool(rng.random() < 0.6) for s in range(3) for i in range(150)}
    b = {(s, i): bool(rng.random() < 0.5) for s in range(3) for i in range(150)}
    start = time.perf_counter()
    paired_difference(a, b, name_a="A", name_b="B", cluster=lambda k: k[0])
    paired_difference(a, b, name_a="A", name_b="B")
    assert time.perf_counter() - start < 1.0
