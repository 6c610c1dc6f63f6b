"""Success-rate statistics against published values and their defining properties."""

from __future__ import annotations

import math

import pytest

from common.stats import (
    adjusted_standard_error,
    clopper_pearson_interval,
    difference_interval,
    format_mean_std,
    format_table,
    mean_std,
    paired_comparison,
    success_trend,
    wilson_interval,
)


@pytest.mark.parametrize(
    "successes, expected",
    [(0, (0.0, 0.2775)), (5, (0.2366, 0.7634)), (10, (0.7225, 1.0)), (1, (0.0179, 0.4042))],
)
def test_wilson_interval_known_values_for_ten_episodes(successes, expected):
    assert wilson_interval(successes, 10) == pytest.approx(expected, abs=5e-5)


@pytest.mark.parametrize(
    "successes, expected", [(0, (0.0, 0.3085)), (5, (0.1871, 0.8129)), (10, (0.6915, 1.0))]
)
def test_clopper_pearson_known_values_for_ten_episodes(successes, expected):
    assert clopper_pearson_interval(successes, 10) == pytest.approx(expected, abs=5e-5)


@pytest.mark.parametrize("successes", [0, 1, 3, 5, 9, 10])
def test_exact_interval_contains_the_wilson_interval_and_the_estimate(successes):
    wilson_low, wilson_high = wilson_interval(successes, 10)
    exact_low, exact_high = clopper_pearson_interval(successes, 10)
    assert exact_low <= wilson_low <= successes / 10 <= wilson_high <= exact_high


def test_interval_narrows_with_more_episodes():
    widths = [high - low for low, high in (wilson_interval(n // 2, n) for n in (10, 50, 100, 1000))]
    assert widths == sorted(widths, reverse=True)
    assert widths[-1] < 0.07


def test_higher_confidence_gives_a_wider_interval():
    low_90, high_90 = wilson_interval(30, 50, confidence=0.90)
    low_99, high_99 = wilson_interval(30, 50, confidence=0.99)
    assert low_99 < low_90 and high_99 > high_90


@pytest.mark.parametrize(
    "call",
    [
        lambda: wilson_interval(11, 10),
        lambda: wilson_interval(-1, 10),
        lambda: wilson_interval(0, 0),
        lambda: wilson_interval(5, 10, confidence=1.0),
        lambda: clopper_pearson_interval(5, 10, confidence=0.0),
    ],
)
def test_bad_counts_and_confidence_are_refused(call):
    with pytest.raises(ValueError):
        call()


def test_adjusted_standard_error_is_never_zero_and_shrinks_with_episodes():
    assert adjusted_standard_error(0, 2) == pytest.approx(math.sqrt(0.25 * 0.75 / 4))
    assert adjusted_standard_error(100, 100) > 0.0
    assert adjusted_standard_error(50, 100) > adjusted_standard_error(500, 1000)


def test_mean_std_uses_the_sample_deviation():
    mean, spread = mean_std([0.93, 0.95, 0.97])
    assert mean == pytest.approx(0.95)
    assert spread == pytest.approx(0.02)


def test_format_mean_std_matches_the_table_one_form():
    assert format_mean_std([0.93, 0.95, 0.97]) == "0.95 ± 0.02"
    assert format_mean_std([0.0, 0.0, 0.0]) == "0.00 ± 0.00"
    assert format_mean_std([0.390, 0.394], digits=3) == "0.392 ± 0.003"
    assert format_mean_std([5733.0, 4265.0], digits=0) == "4,999 ± 1,038"


def test_single_seed_has_no_spread():
    assert math.isnan(mean_std([0.5])[1])
    assert format_mean_std([0.5]) == "0.50"
    with pytest.raises(ValueError):
        mean_std([])


def test_table_has_a_row_per_method_and_averages_each_seed_over_tasks():
    table = format_table(
        {
            "I": {"Fill": [0.62, 0.64, 0.66], "Hang": [0.00, 0.00, 0.00]},
            "IV": {"Fill": [0.93, 0.95, 0.97], "Hang": [0.87, 0.87, 0.87]},
        }
    )
    assert table.splitlines() == [
        "| method | Fill | Hang | Average |",
        "|---|---|---|---|",
        "| I | 0.64 ± 0.02 | 0.00 ± 0.00 | 0.32 ± 0.01 |",
        "| IV | 0.95 ± 0.02 | 0.87 ± 0.00 | 0.91 ± 0.01 |",
    ]


def test_table_refuses_mismatched_tasks_or_seed_counts():
    with pytest.raises(ValueError, match="tasks"):
        format_table({"I": {"Fill": [0.5]}, "II": {"Hang": [0.5]}})
    with pytest.raises(ValueError, match="same number of seeds"):
        format_table({"I": {"Fill": [0.5, 0.6], "Hang": [0.5]}})


def test_paired_comparison_counts_and_exact_p_value():
    first = {seed: seed < 10 for seed in range(20)}
    second = {seed: seed < 9 or seed > 10 for seed in range(20)}
    result = paired_comparison(first, second)
    assert (result.both, result.only_first, result.only_second, result.neither) == (9, 1, 9, 1)
    assert result.p_value == pytest.approx(2 * 11 / 1024)


def test_paired_comparison_of_identical_or_balanced_versions_finds_nothing():
    same = {seed: seed % 3 == 0 for seed in range(30)}
    assert paired_comparison(same, same).p_value == 1.0
    swapped = paired_comparison({1: True, 2: False}, {1: False, 2: True})
    assert (swapped.only_first, swapped.only_second, swapped.p_value) == (1, 1, 1.0)


def test_paired_comparison_is_symmetric():
    first = {seed: seed % 2 == 0 for seed in range(40)}
    second = {seed: seed % 5 != 0 for seed in range(40)}
    forward, backward = paired_comparison(first, second), paired_comparison(second, first)
    assert forward.p_value == backward.p_value
    assert (forward.only_first, forward.only_second) == (backward.only_second, backward.only_first)


def test_paired_comparison_needs_the_same_seeds():
    with pytest.raises(ValueError, match="same seeds"):
        paired_comparison({1: True, 2: False}, {1: True, 3: False})


def test_difference_interval_matches_newcombes_worked_example():
    # Newcombe (1998), Statistics in Medicine 17:873, example (a): 56/70 vs 48/80, method 10.
    low, high = difference_interval(56, 70, 48, 80)
    assert (round(low, 4), round(high, 4)) == (0.0524, 0.3339)
    low, high = difference_interval(0, 10, 10, 10)
    assert -1.0 <= low < high < 0


def test_success_trend_is_the_episode_weighted_least_squares_slope():
    points = [(1000, 10, 100), (2000, 30, 100), (3000, 50, 100)]
    trend = success_trend(points, z=1.0)
    assert trend.slope == pytest.approx(0.2)  # +0.20 success per 1,000 steps
    pooled = 91 / 302  # the window's 90 successes in 300 episodes, one success and one failure added
    assert trend.standard_error == pytest.approx(math.sqrt(pooled * (1 - pooled) / 200))
    assert trend.upper == pytest.approx(trend.slope + trend.standard_error)
    heavier_end = success_trend([(1000, 10, 100), (2000, 30, 100), (3000, 500, 1000)], z=1.0)
    assert heavier_end.slope == pytest.approx(0.2)  # a straight line stays straight whatever the weights


def test_success_trend_never_claims_certainty_from_a_flat_count():
    flat = success_trend([(500, 0, 10), (1000, 0, 10), (1500, 0, 10)], z=2.0)
    assert flat.slope == 0.0 and flat.standard_error > 0.0 and flat.upper > 0.0
    same_step = success_trend([(500, 1, 10), (500, 9, 10)], z=1.0)
    assert same_step.upper == math.inf
    with pytest.raises(ValueError, match="at least two"):
        success_trend([(500, 1, 10)], z=1.0)
