"""``eval.jsonl`` read as one evaluation per version, with a confirmation's top-up pooled in.

A version whose result would end a stage by a plateau or drop can be evaluated again on the top-up seeds
(``controller.confirm_episodes``) before the controller decides; the evaluator logs that top-up as its
own record, and everything that reads the log as a curve sees the two as one evaluation.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from common.contracts import Evaluation
from common.stats import wilson_interval


def with_top_up(evaluation: Evaluation, top_up: Evaluation) -> Evaluation:
    """``evaluation`` and its top-up as one: the episodes pooled, the interval drawn again."""
    if top_up.version != evaluation.version or not top_up.is_top_up or evaluation.top_up_episodes:
        raise ValueError(f"version {top_up.version}'s top-up cannot extend version {evaluation.version}'s "
                         "evaluation (one top-up per evaluation, of the same version)")
    successes = evaluation.successes + top_up.successes
    episodes = evaluation.episodes + top_up.episodes
    low, high = wilson_interval(successes, episodes)
    wall = evaluation.wall_seconds + top_up.wall_seconds
    reused = evaluation.reused_episodes + top_up.reused_episodes
    return dataclasses.replace(
        evaluation, successes=successes, episodes=episodes, success_rate=successes / episodes, ci_low=low,
        ci_high=high, wall_seconds=wall, episodes_per_second=(episodes - reused) / wall if wall > 0 else 0.0,
        actor_deaths=evaluation.actor_deaths + top_up.actor_deaths,
        results=evaluation.results + top_up.results, reused_episodes=reused, top_up_episodes=top_up.episodes)


def evaluations_by_version(records: list[dict[str, Any]]) -> dict[int, Evaluation]:
    """One evaluation per version from ``eval.jsonl``'s records; a top-up whose evaluation is not in
    the log is left out (it cannot be, the top-up is asked for after the evaluation is in)."""
    parsed = [Evaluation.from_dict(record) for record in records]
    evaluations = {evaluation.version: evaluation for evaluation in parsed if not evaluation.is_top_up}
    for top_up in parsed:
        if top_up.is_top_up and top_up.version in evaluations:
            evaluations[top_up.version] = with_top_up(evaluations[top_up.version], top_up)
    return evaluations
