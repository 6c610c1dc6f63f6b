"""The two-stage controller on scripted success curves: when it switches, when it stops, what it keeps."""

from __future__ import annotations

import dataclasses
import json

import pytest

from common.config import ConfigError, from_dict, load_config
from common.contracts import Trigger
from common.jsonl import read_jsonl
from learner.controller import Controller, ControllerConfig, Decision, EvalResult, scaled

STEPS_PER_EVAL = 500


class Driver:
    """Feeds a controller success counts as consecutive versions, in the stage the controller is in."""

    def __init__(self, controller: Controller, episodes: int = 100) -> None:
        self.controller = controller
        self.episodes = episodes
        self.version = 0

    def feed(self, *successes: int) -> list[Decision]:
        decisions = []
        for count in successes:
            self.version += 1
            result = EvalResult(
                version=self.version,
                step=self.version * STEPS_PER_EVAL,
                stage=self.controller.stage,
                successes=count,
                episodes=self.episodes,
            )
            decisions.append(self.controller.observe(result))
        return decisions


def make_driver(episodes: int = 100, log_path=None, **overrides) -> Driver:
    """A driver under the peak rule unless ``rule`` says otherwise (the trend rule's tests say so)."""
    config = ControllerConfig(**{"rule": "peak", **overrides})
    return Driver(Controller(config, batch_size=256, updates_per_round=500, log_path=log_path), episodes)


def actions(decisions: list[Decision]) -> list[str]:
    return [decision.action for decision in decisions]


def test_rising_curve_never_switches():
    driver = make_driver()
    decisions = driver.feed(10, 20, 30, 40, 50, 60, 70, 80, 90)
    assert set(actions(decisions)) == {"continue"}
    assert driver.controller.peak.version == 9
    assert driver.controller.best.version == 9


def test_slow_rise_accumulates_against_a_fixed_peak():
    """+0.03 per evaluation is below the noise band each time, but the peak only moves on a new peak,
    so the rise adds up and keeps resetting the patience count."""
    driver = make_driver(patience=3)
    decisions = driver.feed(*range(30, 31 + 3 * 15, 3))
    assert set(actions(decisions)) == {"continue"}
    assert driver.controller.peak.successes > 60


def test_plateau_switches_after_patience():
    driver = make_driver(patience=5)
    decisions = driver.feed(20, 40, 60, 60, 60, 60, 60)
    assert set(actions(decisions)) == {"continue"}
    switch = driver.feed(60)[0]
    assert switch.action == "switch_to_stage_two"
    assert "plateau" in switch.reason
    assert "no new peak for 5 evaluations" in switch.reason
    assert switch.reload_version == 3
    assert switch.reload_step == 3 * STEPS_PER_EVAL


def test_noisy_plateau_is_neither_a_new_peak_nor_a_drop():
    driver = make_driver(episodes=100, margin=0.02, patience=5, drop_k=2, min_evals=1)
    decisions = driver.feed(60, 62, 58, 61, 59)
    assert set(actions(decisions)) == {"continue"}
    assert driver.controller.peak.version == 1
    assert all(record["state"]["consecutive_drops"] == 0 for record in driver.controller.history)


def test_noisy_plateau_at_fifty_episodes_does_not_drop():
    driver = make_driver(episodes=50, patience=5, drop_k=2, min_evals=1)
    decisions = driver.feed(30, 31, 29, 30, 29)
    assert set(actions(decisions)) == {"continue"}
    assert driver.controller.history[-1]["state"]["consecutive_drops"] == 0


def test_improvement_above_margin_but_within_noise_is_no_new_peak():
    driver = make_driver(episodes=50, margin=0.02)
    driver.feed(30, 33)
    assert driver.controller.peak.version == 1
    assert driver.controller.best.version == 2
    assert driver.controller.history[-1]["numbers"]["new_peak_above"] > 0.66


def test_margin_applies_when_it_exceeds_the_noise():
    driver = make_driver(episodes=1000, margin=0.1)
    driver.feed(500, 550)
    assert driver.controller.peak.version == 1
    driver.feed(610)
    assert driver.controller.peak.version == 3


def test_long_noisy_plateau_ends_as_plateau_not_drop():
    driver = make_driver(episodes=100, patience=5, drop_k=2, min_evals=1)
    decisions = driver.feed(60, 62, 58, 61, 59, 60)
    assert actions(decisions)[-1] == "switch_to_stage_two"
    assert decisions[-1].reason.startswith("switch to stage two, plateau")
    assert decisions[-1].reload_version == 2


def test_drop_past_peak_switches_after_drop_k_and_reloads_the_peak():
    driver = make_driver(drop_k=3, patience=10)
    decisions = driver.feed(20, 40, 60, 45, 45)
    assert set(actions(decisions)) == {"continue"}
    assert "for 2 of 3 evaluations" in decisions[-1].reason
    switch = driver.feed(45)[0]
    assert switch.action == "switch_to_stage_two"
    assert "drop past the peak" in switch.reason
    assert "3 evaluations in a row" in switch.reason
    assert switch.trigger is Trigger.DROP_PAST_PEAK
    assert (switch.reload_version, switch.reload_step) == (3, 3 * STEPS_PER_EVAL)


def test_late_recovery_before_drop_k_does_not_switch():
    driver = make_driver(drop_k=3, patience=10)
    decisions = driver.feed(20, 40, 60, 45, 45, 61, 45, 45, 62)
    assert set(actions(decisions)) == {"continue"}
    assert driver.controller.history[-1]["state"]["consecutive_drops"] == 0


def test_no_decision_before_min_evals():
    driver = make_driver(patience=1, drop_k=1, min_evals=6)
    decisions = driver.feed(50, 50, 50, 50, 50)
    assert set(actions(decisions)) == {"continue"}
    assert "decisions wait for 6 evaluations" in decisions[-1].reason
    assert driver.feed(50)[0].action == "switch_to_stage_two"


def test_forced_switch_ignores_a_rising_curve_and_min_evals():
    driver = make_driver(force_switch_at_eval=2, min_evals=5)
    decisions = driver.feed(10, 30)
    assert actions(decisions) == ["continue", "switch_to_stage_two"]
    assert "force_switch_at_eval=2" in decisions[-1].reason
    assert decisions[-1].reload_version == 2
    assert [decision.trigger for decision in decisions] == [Trigger.NONE, Trigger.FORCED]


def test_stage_one_step_budget_switches():
    driver = make_driver(stage_one_max_steps=3 * STEPS_PER_EVAL)
    decisions = driver.feed(10, 20, 30)
    assert actions(decisions) == ["continue", "continue", "switch_to_stage_two"]
    assert "stage-one step budget" in decisions[-1].reason
    assert decisions[-1].trigger is Trigger.STEP_BUDGET


def test_switch_scales_batch_and_updates_and_passes_reset_optimizer():
    driver = make_driver(force_switch_at_eval=1, reset_optimizer=True)
    switch = driver.feed(40)[0]
    assert (switch.batch_size, switch.updates_per_round, switch.reset_optimizer) == (205, 450, True)
    assert "256 -> 205" in switch.reason and "500 -> 450" in switch.reason
    assert "fresh optimizer state" in switch.reason
    assert driver.controller.stage == 2
    assert (driver.controller.batch_size, driver.controller.updates_per_round) == (205, 450)


def test_kept_optimizer_state_is_passed_through():
    switch = make_driver(force_switch_at_eval=1, reset_optimizer=False).feed(40)[0]
    assert switch.reset_optimizer is False
    assert "optimizer state kept" in switch.reason


def test_scaled_rounds_to_nearest_and_never_reaches_zero():
    assert scaled(256, 0.8) == 205
    assert scaled(500, 0.9) == 450
    assert scaled(5, 0.9) == 5
    assert scaled(1, 0.1) == 1


def test_stage_two_stops_at_its_step_budget():
    driver = make_driver(force_switch_at_eval=1, stage_two_max_steps=2 * STEPS_PER_EVAL)
    driver.feed(40)
    decisions = driver.feed(80, 90)
    assert actions(decisions) == ["continue", "stop"]
    assert "stage-two step budget" in decisions[-1].reason
    assert driver.controller.stopped


def test_stage_two_peak_starts_at_the_reloaded_best():
    driver = make_driver(force_switch_at_eval=3, min_evals=1, patience=3)
    driver.feed(20, 60, 40)
    assert driver.controller.peak.version == 2
    decisions = driver.feed(60, 62, 58)
    assert actions(decisions) == ["continue", "continue", "stop"]
    assert "plateau" in decisions[-1].reason
    assert "peak 0.60 (60/100) at version 2 of stage 1" in decisions[-1].reason


def test_best_over_both_stages_when_stage_two_wins():
    driver = make_driver(force_switch_at_eval=3, patience=3)
    driver.feed(20, 60, 40)
    decisions = driver.feed(70, 80, 80, 80, 80)
    assert actions(decisions)[-1] == "stop"
    best = driver.controller.best
    assert (best.version, best.stage, best.successes) == (5, 2, 80)
    assert "final artifact: version 5 (step 2500, stage 2, 0.80)" in decisions[-1].reason


def test_best_over_both_stages_when_stage_two_does_not_help():
    driver = make_driver(force_switch_at_eval=3, drop_k=2, min_evals=2)
    driver.feed(20, 60, 40)
    decisions = driver.feed(40, 35)
    assert actions(decisions) == ["continue", "stop"]
    assert "drop past the peak" in decisions[-1].reason
    best = driver.controller.best
    assert (best.version, best.stage) == (2, 1)
    assert "final artifact: version 2 " in decisions[-1].reason


def test_single_stage_run_stops_instead_of_switching():
    driver = make_driver(two_stage=False, patience=2, min_evals=1)
    decisions = driver.feed(50, 50, 50)
    assert actions(decisions) == ["continue", "continue", "stop"]
    assert decisions[-1].trigger is Trigger.PLATEAU
    assert driver.controller.stage == 1


def test_late_stage_one_result_counts_only_for_the_best():
    driver = make_driver(force_switch_at_eval=2)
    driver.feed(20, 40)
    state_before = driver.controller.history[-1]["state"]
    late = driver.controller.observe(EvalResult(version=3, step=1500, stage=1, successes=70, episodes=100))
    assert late.action == "continue"
    assert "late stage-one result" in late.reason and "new best" in late.reason
    assert late.trigger is Trigger.LATE_RESULT
    assert driver.controller.best.version == 3
    state_after = driver.controller.history[-1]["state"]
    assert state_after["peak"] == state_before["peak"]
    assert state_after["evals_in_stage"] == state_before["evals_in_stage"] == 0


def test_results_after_stop_keep_stopping_and_still_track_the_best():
    driver = make_driver(force_switch_at_eval=1, stage_two_max_steps=1)
    driver.feed(20, 30)
    assert driver.controller.stopped
    assert driver.feed(90)[0].action == "stop"
    assert driver.controller.best.successes == 90


@pytest.mark.parametrize(
    "result, message",
    [
        (EvalResult(version=2, step=1000, stage=1, successes=1, episodes=10), "increasing order"),
        (EvalResult(version=3, step=100, stage=1, successes=1, episodes=10), "is before step"),
        (EvalResult(version=3, step=1500, stage=2, successes=1, episodes=10), "controller is in stage 1"),
    ],
)
def test_out_of_contract_results_are_refused(result, message):
    driver = make_driver()
    driver.feed(10, 20)
    with pytest.raises(ValueError, match=message):
        driver.controller.observe(result)


def test_stage_two_step_rewound_to_the_checkpoint_is_refused():
    driver = make_driver(force_switch_at_eval=3)
    driver.feed(10, 20, 30)
    with pytest.raises(ValueError, match="not rewind"):
        driver.controller.observe(EvalResult(version=4, step=1000, stage=2, successes=3, episodes=10))


@pytest.mark.parametrize(
    "bad", [{"successes": 11}, {"successes": -1}, {"episodes": 0, "successes": 0}, {"stage": 3}]
)
def test_eval_result_validates(bad):
    fields = {"version": 1, "step": 0, "stage": 1, "successes": 5, "episodes": 10} | bad
    with pytest.raises(ValueError):
        EvalResult(**fields)


# Peak at version 3, plateau switch at version 7 (reloading version 5), new stage-two peaks, then a stop.
CURVE = (20, 40, 60, 60, 61, 59, 60, 60, 70, 72, 71, 69, 70, 70, 70, 70)
CURVE_CONFIG = {"rule": "peak", "patience": 4, "stage_two_max_steps": 20 * STEPS_PER_EVAL}
CURVE_SWITCH_INDEX = 6


def untimed(state: dict) -> dict:
    """A state dict without the wall-clock stamps, which differ between two runs of the same curve."""
    history = [{key: value for key, value in record.items() if key != "time"} for record in state["history"]]
    return state | {"history": history}


def test_scripted_curve_switches_and_stops_where_the_round_trip_tests_expect():
    decisions = make_driver(**CURVE_CONFIG).feed(*CURVE)
    assert actions(decisions).index("switch_to_stage_two") == CURVE_SWITCH_INDEX
    assert decisions[CURVE_SWITCH_INDEX].reload_version == 5
    assert actions(decisions).index("stop") == 12


@pytest.mark.parametrize("cut", [CURVE_SWITCH_INDEX - 1, CURVE_SWITCH_INDEX + 1, CURVE_SWITCH_INDEX + 3])
def test_state_round_trip_continues_with_the_same_decisions(cut):
    uninterrupted = make_driver(**CURVE_CONFIG)
    expected = uninterrupted.feed(*CURVE)

    first = make_driver(**CURVE_CONFIG)
    before = first.feed(*CURVE[:cut])
    state = json.loads(json.dumps(first.controller.state_dict()))
    restored = Controller(ControllerConfig(**CURVE_CONFIG), batch_size=256, updates_per_round=500)
    restored.load_state_dict(state)
    second = Driver(restored)
    second.version = first.version
    after = second.feed(*CURVE[cut:])

    assert before + after == expected
    assert untimed(restored.state_dict()) == untimed(uninterrupted.controller.state_dict())


def test_state_with_an_unknown_format_is_refused():
    controller = make_driver().controller
    state = controller.state_dict() | {"format": 99}
    with pytest.raises(ValueError, match="format"):
        controller.load_state_dict(state)


def test_decision_log_records_every_decision_with_reasons_and_numbers(tmp_path, monkeypatch):
    synced = []
    monkeypatch.setattr("common.jsonl.os.fsync", synced.append)
    log_path = tmp_path / "controller.jsonl"
    driver = make_driver(log_path=log_path, **CURVE_CONFIG)
    decisions = driver.feed(*CURVE)
    assert len(synced) == len(CURVE)

    records = [json.loads(line) for line in log_path.read_text().splitlines()]
    assert len(records) == len(CURVE)
    assert [record["decision"]["action"] for record in records] == actions(decisions)
    assert [record["decision"]["reason"] for record in records] == [d.reason for d in decisions]
    assert records[3]["result"] == {"version": 4, "step": 2000, "stage": 1, "successes": 60, "episodes": 100,
                                 "mean_return": None}
    assert records[3]["numbers"]["success_rate"] == pytest.approx(0.6)
    assert {"new_peak_above", "drop_below", "drop_band", "evals_since_peak"} <= set(records[3]["numbers"])
    switch = next(record for record in records if record["decision"]["action"] == "switch_to_stage_two")
    assert switch["decision"]["batch_size"] == 205
    assert switch["state"]["stage"] == 2
    assert read_jsonl(log_path) == driver.controller.history


def test_resume_from_the_log_continues_the_same_history(tmp_path):
    expected = make_driver(**CURVE_CONFIG).feed(*CURVE)
    log_path = tmp_path / "controller.jsonl"
    cut = CURVE_SWITCH_INDEX + 3

    first = make_driver(log_path=log_path, **CURVE_CONFIG)
    before = first.feed(*CURVE[:cut])
    with open(log_path, "a") as log:
        log.write('{"time": 1.0, "result": {"vers')

    resumed = Controller.resume(ControllerConfig(**CURVE_CONFIG), 256, 500, log_path)
    assert resumed.stage == first.controller.stage == 2
    assert resumed.batch_size == 205
    second = Driver(resumed)
    second.version = cut
    after = second.feed(*CURVE[cut:])

    assert before + after == expected
    records = read_jsonl(log_path)
    assert len(records) == len(CURVE)
    assert [record["decision"]["action"] for record in records] == actions(expected)
    assert log_path.read_text().endswith("\n")


def test_resume_without_a_log_starts_fresh(tmp_path):
    controller = Controller.resume(ControllerConfig(), 256, 500, tmp_path / "controller.jsonl")
    assert controller.stage == 1 and controller.history == []
    controller.observe(EvalResult(version=1, step=500, stage=1, successes=3, episodes=10))
    assert len(read_jsonl(tmp_path / "controller.jsonl")) == 1


def test_fresh_controller_refuses_a_log_with_history(tmp_path):
    log_path = tmp_path / "controller.jsonl"
    make_driver(log_path=log_path).feed(10)
    with pytest.raises(ValueError, match="resume"):
        Controller(ControllerConfig(), 256, 500, log_path=log_path)


def test_corrupt_line_inside_the_log_is_an_error(tmp_path):
    log_path = tmp_path / "controller.jsonl"
    make_driver(log_path=log_path).feed(10, 20)
    lines = log_path.read_text().splitlines()
    log_path.write_text("\n".join([lines[0], "not json", lines[1]]) + "\n")
    with pytest.raises(ValueError, match="line 2"):
        read_jsonl(log_path)


def test_config_loads_through_the_project_loader():
    config = load_config(ControllerConfig, overrides=["force_switch_at_eval=2", "reset_optimizer=true"])
    assert config.force_switch_at_eval == 2 and config.reset_optimizer is True
    assert config.batch_scale == 0.8 and config.updates_scale == 0.9


@pytest.mark.parametrize(
    "data, key",
    [
        ({"patience": 0}, "patience"),
        ({"drop_k": 0}, "drop_k"),
        ({"margin": 1.5}, "margin"),
        ({"batch_scale": 0.0}, "batch_scale"),
        ({"stage_two_max_steps": 0}, "stage_two_max_steps"),
        ({"noise_z": -1.0}, "noise_z"),
    ],
)
def test_bad_config_values_name_the_key(data, key):
    with pytest.raises(ConfigError, match=key):
        from_dict(ControllerConfig, data, prefix="controller")


def test_stage_two_budget_counts_from_where_stage_two_training_began():
    config = ControllerConfig(force_switch_at_eval=1, stage_two_max_steps=100, min_evals=1)
    controller = Controller(config, batch_size=256, updates_per_round=500)
    switch = controller.observe(EvalResult(version=1, step=100, stage=1, successes=5, episodes=10))
    assert switch.action == "switch_to_stage_two"
    controller.stage_two_started(400)  # the learner finished stage-one rounds before switching
    later = controller.observe(EvalResult(version=2, step=450, stage=2, successes=5, episodes=10))
    assert later.action == "continue"
    at_budget = controller.observe(EvalResult(version=3, step=500, stage=2, successes=5, episodes=10))
    assert at_budget.action == "stop"


def test_stage_two_started_outside_stage_two_is_an_error():
    controller = Controller(ControllerConfig(), batch_size=256, updates_per_round=500)
    with pytest.raises(ValueError, match="right after a switch"):
        controller.stage_two_started(10)


def test_a_curve_flat_at_zero_is_not_a_plateau_until_learning_starts():
    driver = make_driver(episodes=10, patience=3, min_evals=3)
    decisions = driver.feed(0, 0, 0, 0, 0, 0)
    assert set(actions(decisions)) == {"continue"}
    assert "min_peak_success 0.00" in decisions[-1].reason
    decisions = driver.feed(2, 2, 2, 2)
    assert actions(decisions) == ["continue", "continue", "continue", "switch_to_stage_two"]
    assert "plateau" in decisions[-1].reason and driver.controller.best.version == 7


def test_a_budget_still_ends_a_stage_that_never_learned():
    driver = make_driver(episodes=10, stage_one_max_steps=3 * STEPS_PER_EVAL, two_stage=False)
    assert actions(driver.feed(0, 0, 0)) == ["continue", "continue", "stop"]


def test_min_peak_success_must_be_a_rate():
    with pytest.raises(ValueError, match="min_peak_success"):
        ControllerConfig(min_peak_success=1.0)


def test_ties_in_success_go_to_the_higher_mean_return():
    controller = Controller(ControllerConfig(), batch_size=256, updates_per_round=500)
    for version, mean_return in enumerate([20.0, 45.0, 30.0], start=1):
        controller.observe(EvalResult(version=version, step=version * STEPS_PER_EVAL, stage=1, successes=0,
                                      episodes=10, mean_return=mean_return))
    assert controller.best.version == 2
    controller.observe(EvalResult(version=4, step=4 * STEPS_PER_EVAL, stage=1, successes=1, episodes=10,
                                  mean_return=10.0))
    assert controller.best.version == 4  # success first: the return only breaks ties


def test_without_returns_ties_go_to_the_earliest():
    driver = make_driver(episodes=10)
    driver.feed(0, 0, 0)
    assert driver.controller.best.version == 1


def reopened_after_budget_stop(tmp_path, stopped_config: dict, resumed_config: dict, curve: tuple[int, ...]):
    """Run ``curve`` under ``stopped_config`` into the log, then resume it from the log under
    ``resumed_config``; returns the resumed controller and what reopening it said."""
    log_path = tmp_path / "controller.jsonl"
    driver = make_driver(episodes=10, log_path=log_path, **stopped_config)
    assert actions(driver.feed(*curve))[-1] == "stop"
    resumed = Controller.resume(ControllerConfig(**resumed_config), 256, 500, log_path)
    assert resumed.stopped
    return resumed, resumed.reopen_if_budget_raised(), driver.version


def test_a_raised_stage_one_budget_reopens_a_run_stopped_at_its_budget(tmp_path):
    stopped = {"stage_one_max_steps": 3 * STEPS_PER_EVAL, "two_stage": False}
    raised = {**stopped, "stage_one_max_steps": 5 * STEPS_PER_EVAL}
    controller, outcome, version = reopened_after_budget_stop(tmp_path, stopped, raised, (0, 0, 0))
    assert not controller.stopped and outcome.startswith("reopened: stage 1 continues past step 1500")
    driver = Driver(controller, episodes=10)
    driver.version = version
    assert actions(driver.feed(0, 0)) == ["continue", "stop"]
    assert "stage-one step budget reached: step 2500 >= 2500" in controller.history[-1]["decision"]["reason"]
    again = Controller.resume(ControllerConfig(**raised), 256, 500, tmp_path / "controller.jsonl")
    assert again.reopen_if_budget_raised().startswith("still stopped") and again.stopped


def test_a_raised_stage_two_budget_reopens_stage_two(tmp_path):
    stopped = {"force_switch_at_eval": 1, "stage_two_max_steps": 2 * STEPS_PER_EVAL}
    raised = {**stopped, "stage_two_max_steps": 4 * STEPS_PER_EVAL}
    controller, outcome, _ = reopened_after_budget_stop(tmp_path, stopped, raised, (3, 3, 3))
    assert controller.stage == 2 and not controller.stopped and "stage 2 continues" in outcome


def test_an_unraised_budget_says_which_key_to_raise(tmp_path):
    stopped = {"stage_one_max_steps": 3 * STEPS_PER_EVAL, "two_stage": False}
    controller, outcome, _ = reopened_after_budget_stop(tmp_path, stopped, stopped, (0, 0, 0))
    assert controller.stopped and "raise controller.stage_one_max_steps" in outcome


def test_a_plateau_stop_stands_whatever_the_budgets(tmp_path):
    stopped = {"patience": 2, "min_evals": 2, "two_stage": False}
    raised = {**stopped, "stage_one_max_steps": 100 * STEPS_PER_EVAL}
    controller, outcome, _ = reopened_after_budget_stop(tmp_path, stopped, raised, (5, 5, 5))
    assert controller.stopped and "decision stands" in outcome


def test_a_log_from_before_stopped_by_budget_reopens_by_its_stop_reason(tmp_path):
    stopped = {"stage_one_max_steps": 3 * STEPS_PER_EVAL, "two_stage": False}
    log_path = tmp_path / "controller.jsonl"
    assert actions(make_driver(episodes=10, log_path=log_path, **stopped).feed(0, 0, 0))[-1] == "stop"
    records = read_jsonl(log_path)
    for record in records:
        del record["state"]["stopped_by_budget"]
    log_path.write_text("".join(json.dumps(record) + "\n" for record in records))
    raised = ControllerConfig(**{**stopped, "stage_one_max_steps": 5 * STEPS_PER_EVAL})
    controller = Controller.resume(raised, 256, 500, log_path)
    assert controller.reopen_if_budget_raised().startswith("reopened") and not controller.stopped


def test_the_log_records_the_trigger_and_old_logs_read_as_none(tmp_path):
    log = tmp_path / "controller.jsonl"
    driver = make_driver(log_path=log, patience=2, min_evals=1)
    driver.feed(50, 50, 50)
    records = read_jsonl(log)
    assert [record["decision"]["trigger"] for record in records] == ["none", "none", "plateau"]
    assert Decision.from_dict(records[-1]["decision"]).trigger is Trigger.PLATEAU
    old = {key: value for key, value in records[-1]["decision"].items() if key != "trigger"}
    assert Decision.from_dict(old).trigger is Trigger.NONE


def test_a_new_peak_names_a_threshold_it_cleared():
    """7/10 after 5/10 clears a noise band of 0.198; printed at two decimals the reason would say a 0.70
    had to beat 0.70."""
    driver = make_driver(episodes=10, min_evals=1)
    _, rise = driver.feed(5, 7)
    assert driver.controller.peak.version == 2
    assert "(needed > 0.698)" in rise.reason


def test_a_peak_beyond_reach_is_said_to_be_so():
    """After 9/10 the noise band of 10 episodes puts the next peak above 1; the reason says that no
    success rate can reach it, so the patience count runs on to a plateau whatever comes."""
    driver = make_driver(episodes=10, min_evals=1)
    _, level = driver.feed(9, 9)
    assert "out of reach with this many episodes per evaluation" in level.reason
    _, _, _, low = make_driver(episodes=100).feed(10, 20, 30, 30)
    assert "out of reach" not in low.reason


def trend_driver(log_path=None, **overrides) -> Driver:
    """The trend rule at 100 episodes per version and 500 steps between versions."""
    return make_driver(log_path=log_path, **{"rule": "trend", "window": 5, "min_rise": 0.1, **overrides})


def test_trend_rule_keeps_a_rising_curve_in_stage_one():
    decisions = trend_driver().feed(10, 20, 30, 40, 50, 60, 70, 80, 90)
    assert set(actions(decisions)) == {"continue"}
    assert "a rise of +0.400 over versions 5-9 (steps 2500-4500, 500 episodes)" in decisions[-1].reason


def test_trend_rule_switches_once_the_window_is_flat():
    decisions = trend_driver().feed(20, 40, 60, 80, 80, 80, 80, 80, 80, 80)
    switch_at = actions(decisions).index("switch_to_stage_two")
    assert switch_at == 7  # the first window of five that holds only the plateau
    assert decisions[switch_at].trigger is Trigger.PLATEAU
    reason = decisions[switch_at].reason
    assert "plateau: success no longer rises, a rise of +0.000 over versions 4-8" in reason
    assert "< min_rise 0.100" in reason
    assert decisions[switch_at].reload_version == 4  # the first version at the plateau's rate


def test_trend_rule_calls_a_falling_window_a_drop():
    decisions = trend_driver().feed(30, 60, 90, 80, 70, 60)
    assert actions(decisions) == ["continue"] * 5 + ["switch_to_stage_two"]
    assert decisions[-1].trigger is Trigger.DROP_PAST_PEAK
    assert "success is falling, a rise of -0.080 over versions 2-6" in decisions[-1].reason
    assert decisions[-1].reload_version == 3


def test_trend_rule_waits_for_a_full_window_and_for_learning():
    driver = trend_driver(window=4, min_evals=2)
    first = driver.feed(0, 0, 0, 0, 0, 0)
    assert set(actions(first)) == {"continue"}
    assert "3 of the 4 evaluations a trend needs" in first[2].reason
    assert "min_peak_success" in first[-1].reason


def test_trend_rule_stage_two_judges_its_own_evaluations():
    driver = trend_driver(stage_two_max_steps=100 * STEPS_PER_EVAL)
    driver.feed(20, 40, 60, 80, 80, 80, 80, 80)
    assert driver.controller.stage == 2
    decisions = driver.feed(80, 80, 80, 80)
    assert "of the 5 evaluations a trend needs" in decisions[-1].reason
    assert actions(driver.feed(80)) == ["stop"]
    assert driver.controller.history[-1]["numbers"]["window_versions"] == [9, 10, 11, 12, 13]


@pytest.mark.parametrize("cut", [3, 6, 9])
def test_trend_rule_resumes_with_the_same_window(tmp_path, cut):
    curve = (20, 40, 60, 80, 82, 79, 80, 81, 80, 80, 78, 80, 80, 79)
    expected = trend_driver().feed(*curve)
    log_path = tmp_path / "controller.jsonl"
    first = trend_driver(log_path=log_path)
    before = first.feed(*curve[:cut])
    config = first.controller.config
    resumed = Driver(Controller.resume(config, 256, 500, log_path))
    resumed.version = first.version
    assert before + resumed.feed(*curve[cut:]) == expected


def test_a_log_without_the_window_rebuilds_it_from_the_history(tmp_path):
    log_path = tmp_path / "controller.jsonl"
    driver = trend_driver(log_path=log_path)
    driver.feed(20, 40, 60, 80, 80, 80)
    records = read_jsonl(log_path)
    for record in records:
        del record["state"]["stage_results"]
    log_path.write_text("".join(json.dumps(record) + "\n" for record in records))
    resumed = Controller.resume(driver.controller.config, 256, 500, log_path)
    assert resumed.state_dict()["stage_results"] == driver.controller.state_dict()["stage_results"]


def test_preview_decides_as_observe_would_and_changes_nothing(tmp_path):
    log_path = tmp_path / "controller.jsonl"
    controller = trend_driver(log_path=log_path, confirm_episodes=50).controller
    Driver(controller).feed(20, 40, 60, 80, 80, 80, 80)
    before = controller.state_dict()
    flat = EvalResult(version=8, step=8 * STEPS_PER_EVAL, stage=1, successes=80, episodes=100)
    preview = controller.preview(flat)
    assert preview.trigger is Trigger.PLATEAU and controller.needs_confirmation(flat)
    assert controller.state_dict() == before and len(read_jsonl(log_path)) == 7
    assert controller.observe(flat) == preview


def test_only_a_plateau_or_drop_asks_for_confirming_episodes():
    rising = EvalResult(version=8, step=8 * STEPS_PER_EVAL, stage=1, successes=95, episodes=100)
    controller = trend_driver(confirm_episodes=50).controller
    Driver(controller).feed(20, 30, 40, 50, 60, 70, 80)
    assert not controller.needs_confirmation(rising)
    at_budget = trend_driver(confirm_episodes=50, stage_one_max_steps=8 * STEPS_PER_EVAL).controller
    Driver(at_budget).feed(20, 40, 60, 80, 80, 80, 80)
    flat = dataclasses.replace(rising, successes=80)
    assert at_budget.preview(flat).trigger is Trigger.STEP_BUDGET and not at_budget.needs_confirmation(flat)
    deciding_at_once = trend_driver().controller
    Driver(deciding_at_once).feed(20, 40, 60, 80, 80, 80, 80)
    assert deciding_at_once.preview(flat).trigger is Trigger.PLATEAU
    assert not deciding_at_once.needs_confirmation(flat)
    with pytest.raises(ValueError, match="confirm_episodes must be >= 0"):
        ControllerConfig(confirm_episodes=-1)


def test_unknown_rule_and_short_window_are_refused():
    with pytest.raises(ValueError, match="rule must be one of trend, peak"):
        ControllerConfig(rule="vibes")
    with pytest.raises(ValueError, match="window must be at least 2"):
        ControllerConfig(window=1)


def test_evaluations_to_decide_per_rule_and_stage():
    trend = ControllerConfig(rule="trend", window=8, min_evals=3)
    assert trend.evaluations_to_decide(1) == trend.evaluations_to_decide(2) == 8
    peak = ControllerConfig(rule="peak", patience=3, drop_k=2, min_evals=1)
    assert (peak.evaluations_to_decide(1), peak.evaluations_to_decide(2)) == (3, 2)
