"""Statistics for evaluation success rates: confidence intervals, seed summaries, paired comparisons.

A success rate from 50 or 100 episodes is an estimate with a spread of several points; these helpers
put that spread next to every number so that two versions are not told apart by noise. Pure Python
(scipy only for the exact Clopper-Pearson interval, imported when that is asked for).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass


def _check_counts(successes: int, episodes: int) -> None:
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    if not 0 <= successes <= episodes:
        raise ValueError(f"successes must lie in 0..{episodes}, got {successes}")


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie strictly between 0 and 1, got {confidence}")


def _two_sided_z(confidence: float) -> float:
    _check_confidence(confidence)
    return statistics.NormalDist().inv_cdf(0.5 + confidence / 2.0)


def wilson_interval(successes: int, episodes: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval: unlike the normal approximation it stays inside [0, 1] and is not empty
    at 0 or all successes, which are common success rates on the hard soft-body tasks."""
    _check_counts(successes, episodes)
    z = _two_sided_z(confidence)
    rate = successes / episodes
    z2_over_n = z * z / episodes
    centre = (rate + z2_over_n / 2.0) / (1.0 + z2_over_n)
    spread = math.sqrt(rate * (1.0 - rate) / episodes + z2_over_n / (4.0 * episodes))
    half_width = z / (1.0 + z2_over_n) * spread
    low = 0.0 if successes == 0 else centre - half_width
    high = 1.0 if successes == episodes else centre + half_width
    return low, high


def clopper_pearson_interval(successes: int, episodes: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (conservative) binomial interval from beta quantiles; coverage is never below ``confidence``."""
    from scipy.stats import beta

    _check_counts(successes, episodes)
    _check_confidence(confidence)
    alpha = 1.0 - confidence
    failures = episodes - successes
    low = 0.0 if successes == 0 else float(beta.ppf(alpha / 2.0, successes, failures + 1))
    high = 1.0 if failures == 0 else float(beta.ppf(1.0 - alpha / 2.0, successes + 1, failures))
    return low, high


def adjusted_standard_error(successes: int, episodes: int) -> float:
    """Standard error of a success rate after adding one success and one failure (Agresti & Caffo, 2000).

    Meant for comparing two rates: the plain binomial error is zero at 0/n and n/n, which would make any
    difference from such an estimate look significant; the adjustment keeps it honest for small counts.
    """
    _check_counts(successes, episodes)
    adjusted_rate = (successes + 1) / (episodes + 2)
    return math.sqrt(adjusted_rate * (1.0 - adjusted_rate) / (episodes + 2))


@dataclass(frozen=True)
class Trend:
    """A success curve's slope over a few evaluations, in success per 1,000 gradient steps."""

    slope: float
    standard_error: float
    upper: float
    """slope + z standard errors: the fastest rise the window still allows."""


def success_trend(points: Sequence[tuple[int, int, int]], z: float) -> Trend:
    """Least-squares slope of success rate against step over ``(step, successes, episodes)`` points, each
    weighted by its episodes, with the binomial standard error of the window's pooled rate (one success
    and one failure added, so 0/n and n/n do not make it zero). With every point at one step the slope is
    0 and its error infinite: nothing can be said."""
    if len(points) < 2:
        raise ValueError(f"a trend needs at least two evaluations, got {len(points)}")
    for _, successes, episodes in points:
        _check_counts(successes, episodes)
    total = sum(episodes for _, _, episodes in points)
    x_mean = sum(episodes * step / 1000.0 for step, _, episodes in points) / total
    y_mean = sum(successes for _, successes, _ in points) / total
    sxx = sum(episodes * (step / 1000.0 - x_mean) ** 2 for step, _, episodes in points)
    if sxx == 0.0:
        return Trend(0.0, math.inf, math.inf)
    sxy = sum(episodes * (step / 1000.0 - x_mean) * (successes / episodes - y_mean)
              for step, successes, episodes in points)
    pooled = (sum(successes for _, successes, _ in points) + 1) / (total + 2)
    slope = sxy / sxx
    standard_error = math.sqrt(pooled * (1.0 - pooled) / sxx)
    return Trend(slope, standard_error, slope + z * standard_error)


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (n - 1) across seeds; the deviation is NaN for a single value."""
    if not values:
        raise ValueError("mean_std needs at least one value")
    spread = statistics.stdev(values) if len(values) > 1 else math.nan
    return statistics.fmean(values), spread


def format_mean_std(values: Sequence[float], digits: int = 2) -> str:
    """The paper's Table I cell, e.g. ``0.95 ± 0.02`` (thousands grouped, as in ``5,241 ± 846``); a single
    seed gives the mean alone (spread unknown)."""
    mean, spread = mean_std(values)
    if math.isnan(spread):
        return f"{mean:,.{digits}f}"
    return f"{mean:,.{digits}f} ± {spread:,.{digits}f}"


def format_table(results: Mapping[str, Mapping[str, Sequence[float]]], digits: int = 2) -> str:
    """Markdown table in the shape of the paper's Table I: one row per method, one column per task.

    ``results[method][task]`` holds one success rate per seed. The Average column averages each seed's
    rates over the tasks first and then reports mean ± std over seeds, so its spread is that of the
    average itself (the paper does not say how it computed its Average spread).
    """
    if not results:
        raise ValueError("format_table needs at least one method")
    tasks = list(next(iter(results.values())))
    lines = ["| method | " + " | ".join([*tasks, "Average"]) + " |", "|---" * (len(tasks) + 2) + "|"]
    for method, per_task in results.items():
        if list(per_task) != tasks:
            raise ValueError(f"method {method!r} has tasks {list(per_task)}, expected {tasks}")
        seed_counts = {len(per_task[task]) for task in tasks}
        if len(seed_counts) != 1:
            raise ValueError(f"method {method!r}: every task needs the same number of seeds for the average")
        per_seed_average = [statistics.fmean(rates) for rates in zip(*per_task.values(), strict=True)]
        cells = [format_mean_std(per_task[task], digits) for task in tasks]
        cells.append(format_mean_std(per_seed_average, digits))
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def difference_interval(successes: int, episodes: int, reference_successes: int, reference_episodes: int,
                        confidence: float = 0.95) -> tuple[float, float]:
    """Interval of the difference of two independent success rates (first minus reference), Newcombe's
    hybrid score method: it combines the two Wilson intervals, so it stays inside [-1, 1] and behaves at
    0 and 1 successes, unlike the plain normal approximation."""
    rate, reference = successes / episodes, reference_successes / reference_episodes
    low, high = wilson_interval(successes, episodes, confidence)
    reference_low, reference_high = wilson_interval(reference_successes, reference_episodes, confidence)
    difference = rate - reference
    return (difference - math.hypot(rate - low, reference_high - reference),
            difference + math.hypot(high - rate, reference - reference_low))


@dataclass(frozen=True)
class PairedComparison:
    """Two versions evaluated on the same seeds: per-seed agreement and McNemar's exact p-value."""

    both: int
    only_first: int
    only_second: int
    neither: int
    p_value: float


def paired_comparison(first: Mapping[Hashable, bool], second: Mapping[Hashable, bool]) -> PairedComparison:
    """Compare per-seed successes (seed, or any key of an episode, -> success) of two versions with
    McNemar's exact test.

    Only the discordant seeds (one version succeeds, the other fails) carry information about which is
    better; on a shared seed list this is far more sensitive than comparing two independent rates.
    """
    if first.keys() != second.keys():
        missing = sorted(set(first) ^ set(second))
        raise ValueError(f"both versions must be evaluated on the same seeds; unmatched: {missing[:10]}")
    both = sum(1 for seed in first if first[seed] and second[seed])
    only_first = sum(1 for seed in first if first[seed] and not second[seed])
    only_second = sum(1 for seed in first if second[seed] and not first[seed])
    discordant = only_first + only_second
    if discordant == 0:
        p_value = 1.0
    else:
        tail = sum(math.comb(discordant, i) for i in range(min(only_first, only_second) + 1))
        p_value = min(1.0, 2 * tail / 2**discordant)
    return PairedComparison(both, only_first, only_second, len(first) - both - discordant, p_value)


def format_p_value(p_value: float) -> str:
    """Two decimals, or two significant digits below 0.01, where "0.00" would hide how small it is."""
    return f"{p_value:.2f}" if p_value >= 0.01 else f"{p_value:.1e}"
