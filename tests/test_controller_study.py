"""The controller study: simulated curves with known truth, fed to the real controller."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from common.config import ConfigError
from learner.controller import ControllerConfig
from learner.controller_study import Cadence, draw_curve, main, study

REPO = Path(__file__).resolve().parents[1]
CANARY_DECIDE = ["--config", str(REPO / "configs/results/canary_learn.toml"),
                 "--config", str(REPO / "configs/results/canary_decide.toml")]


def test_curve_families_have_the_truth_they_claim():
    import random

    cadence = Cadence(episodes=20, steps_per_version=400, budget=5600)
    rng = random.Random(1)
    plateau = draw_curve("plateau", cadence, rng)
    assert plateau.steps[-1] == 5600 and len(plateau.steps) == 14
    after = [rate for step, rate in zip(plateau.steps, plateau.rates, strict=True)
             if step >= plateau.change_step]
    assert max(plateau.rates) - min(after) <= 0.02 + 1e-9
    peak = draw_curve("peak", cadence, rng)
    top = max(range(len(peak.rates)), key=peak.rates.__getitem__)
    assert peak.rates[-1] < peak.rates[top] and peak.steps[top] <= peak.change_step + 400
    late = draw_curve("late", cadence, rng)
    take_off = next(i for i, rate in enumerate(late.rates) if rate != late.rates[0])
    assert take_off >= 2 and late.rates[-1] > late.rates[0] + 0.25
    rising = draw_curve("rising", cadence, rng)
    assert rising.change_step is None
    assert all(b > a for a, b in zip(rising.rates, rising.rates[1:], strict=False))


def test_a_few_hundred_curves_separate_a_sparse_cadence_from_a_dense_one():
    """400 curves per cadence in about a second: with three versions before the budget no rule can decide
    (the canary recipe before issue 44); at the shipped cadence the trend rule catches most plateaus and
    peaks, and switches on fewer rising curves than on plateaus."""
    rules = {"trend": ControllerConfig(rule="trend", window=8, min_rise=0.14)}
    sparse = study(rules, Cadence(episodes=10, steps_per_version=2000, budget=5600), 100, seed=0)["trend"]
    assert all(summary.decided_fraction == 0.0 for summary in sparse)
    dense = {s.family: s for s in study(rules, Cadence(20, 400, 5600), 100, seed=0)["trend"]}
    assert dense["plateau"].decided_fraction > 0.7 and dense["peak"].decided_fraction > 0.9
    assert dense["rising"].decided_fraction < dense["plateau"].decided_fraction / 2
    assert 0.0 <= dense["plateau"].median_regret < 0.05
    assert dense["plateau"].median_delay_versions is not None
    assert dense["rising"].median_delay_versions is None


def test_a_success_floor_keeps_late_risers_from_switching_on_their_floor():
    """The quickstarts sit near zero for half of stage one: min_peak_success keeps that from being a
    plateau."""
    cadence = Cadence(episodes=100, steps_per_version=2000, budget=35000)
    rules = {str(floor): ControllerConfig(rule="trend", window=8, trend_z=1.5, min_rise=0.1,
                                          min_peak_success=floor) for floor in (0.0, 0.3)}
    late = {name: next(s for s in summaries if s.family == "late")
            for name, summaries in study(rules, cadence, 60, seed=0).items()}
    assert late["0.0"].early_fraction > 0.2 and late["0.3"].early_fraction < late["0.0"].early_fraction / 2


def test_confirming_on_a_top_up_cuts_false_switches_for_a_tenth_more_episodes():
    """At the CPU canary's 20 episodes per version: 20 more episodes of a version on which the trend
    rule would switch turn away about a quarter of the false switches on rising curves, keep nearly
    every plateau and peak, and cost about a tenth more evaluation."""
    at_once = ControllerConfig(rule="trend", window=8, min_rise=0.14)
    rules = {"at once": at_once, "confirmed": dataclasses.replace(at_once, confirm_episodes=20)}
    results = {name: {s.family: s for s in summaries}
               for name, summaries in study(rules, Cadence(20, 400, 5600), 100, seed=0).items()}
    once, confirmed = results["at once"], results["confirmed"]
    assert confirmed["rising"].decided_fraction <= once["rising"].decided_fraction - 0.04
    for family in ("plateau", "peak"):
        assert confirmed[family].decided_fraction >= once[family].decided_fraction - 0.05
    for family in ("plateau", "rising"):
        assert once[family].mean_episodes < confirmed[family].mean_episodes < 1.2 * once[family].mean_episodes
    assert once["plateau"].mean_episodes <= 20 * 14  # at most every version of the budget


def test_the_study_is_reproducible_and_writes_its_json(tmp_path, capsys):
    out = tmp_path / "study.json"
    args = [*CANARY_DECIDE, "--curves", "30", "--seed", "3", "--json", str(out)]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "20 episodes per version, a version every 400 steps, stage-one budget 5,600 steps" in first
    assert main(args) == 0
    assert capsys.readouterr().out == first
    payload = json.loads(out.read_text())
    assert payload["rule_sets"]["this config"]["config"]["window"] == 8
    assert [f["family"] for f in payload["rule_sets"]["this config"]["families"]] == [
        "plateau", "peak", "flat", "rising", "late"]


def test_replay_of_a_committed_run_shows_why_only_the_budget_decided(capsys):
    run = REPO / "docs/results/records/results/canary_learn_chunk10-method_IV-seed0"
    assert main([*CANARY_DECIDE, "--compare", "--replay", str(run)]) == 0
    text = capsys.readouterr().out
    assert "10/10@2,000, 7/10@4,000, 8/10@5,600" in text
    assert "this config: switch_to_stage_two (step_budget)" in text


def test_bad_study_arguments_are_refused():
    with pytest.raises(ConfigError, match="--curves must be at least 1"):
        main(["--curves", "0"])
