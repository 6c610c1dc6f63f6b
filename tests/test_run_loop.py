"""The training loop (learner.run) in process: a real trainer on synthetic data, a real controller and
run directory, and a scripted evaluator in place of the Ray one, so the loop's own rules are checked in
seconds: version order, skipped versions, budgets, the stage switch, and resume after a kill.

The real evaluator and env actors are tested in tests/test_evaluator.py and end to end through
``learner.main`` in tests/test_learner_main.py.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from common.checkpoint import load_checkpoint
from common.contracts import EpisodeResult, EvalResult, Evaluation, Trigger, WeightsVersion
from common.data.source import InMemoryBatchSource
from common.jsonl import JsonlAppender, read_jsonl
from common.run_files import RunFiles, RunState
from evaluator.history import evaluations_by_version
from learner.config import load_run_config
from learner.run import Run

pytestmark = pytest.mark.usefixtures("single_thread")
EPISODES = 3


class ScriptedEvaluator:
    """Evaluates nothing: each submitted version succeeds on ``successes(version)`` of ``EPISODES``
    episodes, a top-up of n episodes on ``top_up_successes(version)`` of them. Versions finish only when
    ``release`` says so (all at once, by default), and finished ones are written to eval.jsonl as the
    real evaluator does."""

    def __init__(self, files: RunFiles, successes=lambda version: 1, hold=False,
                 top_up_successes=lambda version: 0):
        self.files = files
        self.successes = successes
        self.top_up_successes = top_up_successes
        self.hold = hold
        self.top_ups: list[tuple[int, int]] = []  # (version, episodes) of each top-up asked for
        self.top_up_size: dict[int, int] = {}
        self.submitted: list[WeightsVersion] = []
        self.finished_before: dict[int, dict] = {}  # per version: the episodes a resumed run passed on
        self.weights: list[dict[str, np.ndarray]] = []
        self.pending: dict[int, WeightsVersion] = {}
        self.ready: list[int] = []
        self.total_deaths = 0
        self.history = JsonlAppender(files.eval_log)

    def submit(self, version: WeightsVersion, weights, finished=None, top_up=0) -> None:
        assert isinstance(weights["head.action_low"], np.ndarray)
        assert version.version not in self.pending
        self.finished_before[version.version] = dict(finished or {})
        if top_up:
            self.top_ups.append((version.version, top_up))
            self.top_up_size[version.version] = top_up
        else:
            self.submitted.append(version)
        self.weights.append(weights)
        self.pending[version.version] = version
        if not self.hold:
            self.ready.append(version.version)

    def release(self, *versions: int) -> None:
        self.ready.extend(versions)

    def poll(self) -> list[Evaluation]:
        done = []
        for number in self.ready:
            version = self.pending.pop(number)
            top_up = self.top_up_size.pop(number, 0)
            successes = self.top_up_successes(number) if top_up else self.successes(number)
            seeds = range(EPISODES, EPISODES + top_up) if top_up else range(EPISODES)
            evaluation = Evaluation(
                version=number, step=version.step, stage=version.stage, successes=successes,
                episodes=len(seeds), success_rate=successes / len(seeds), ci_low=0.0, ci_high=1.0,
                wall_seconds=1.0, episodes_per_second=3.0, actor_deaths=0,
                results=[EpisodeResult(seed=seed, success=seed - seeds.start < successes, steps=5,
                                       episode_return=float(number), wall_seconds=0.3,
                                       version=number).to_dict() for seed in seeds],
                top_up_episodes=len(seeds) if top_up else 0)
            self.history.append(evaluation.to_dict())
            done.append(evaluation)
        self.ready = []
        return done

    def outstanding(self) -> int:
        return len(self.pending)

    def grow_to_fit(self) -> int:
        return 0

    def close(self) -> None:
        pass


def synthetic_source() -> InMemoryBatchSource:
    rng = np.random.default_rng(0)
    samples, points = 60, 16
    arrays = {"xyz": rng.normal(size=(samples, points, 3)).astype(np.float32),
              "rgb": rng.random((samples, points, 3)).astype(np.float32),
              "state": rng.normal(size=(samples, 5)).astype(np.float32),
              "action": np.tanh(rng.normal(size=(samples, 3))).astype(np.float32)}
    return InMemoryBatchSource(arrays, np.repeat(np.arange(6), 10), seed=1, val_fraction=0.2)


def config_with(*overrides: str):
    base = ["policy.backbone=pointnet", "policy.qvel=keep", "policy.action_chunk=1", "trainer.batch_size=8",
            "trainer.updates_per_round=2", "trainer.validation_batch_size=32",
            "trainer.keep_host_memory=false", "run.device=cpu", "eval.eval_every=1",
            "controller.patience=100", "controller.min_evals=100"]
    return load_run_config([], base + list(overrides))


def start(tmp_path, config, resume=False, **evaluator_options):
    made = {}

    def factory(_config, files, _spec):
        made["evaluator"] = ScriptedEvaluator(files, **evaluator_options)
        return made["evaluator"]

    run = Run(config, tmp_path / "run", resume=resume, source=synthetic_source(), evaluator_factory=factory)
    return run, made["evaluator"]


def observed(run: Run) -> list[int]:
    return [record["result"]["version"] for record in run.controller.history]


def test_versions_reach_the_controller_in_order_whatever_order_they_finish(tmp_path):
    run, evaluator = start(tmp_path, config_with(), hold=True)
    for _ in range(3):
        run.trainer.train_round()
        run.submit_evaluation(force=True)
    evaluator.release(3, 2)
    run.observe_finished()
    assert observed(run) == []  # 2 and 3 wait for 1
    evaluator.release(1)
    run.observe_finished()
    assert observed(run) == [1, 2, 3]
    assert [v.step for v in evaluator.submitted] == [2, 4, 6]


def test_with_a_weight_average_the_evaluator_gets_the_average_that_the_version_file_deploys(tmp_path):
    run, evaluator = start(tmp_path, config_with("trainer.ema_decay=0.9"), hold=True)
    run.trainer.train_round()
    run.submit_evaluation(force=True)
    deployed = load_checkpoint(run.files.version(1))["model"]
    name = "head.mlp.0.weight"
    np.testing.assert_array_equal(evaluator.weights[0][name], deployed[name].numpy())
    assert not np.array_equal(evaluator.weights[0][name], run.trainer.policy.state_dict()[name].numpy())
    run.close()


def test_a_backed_up_evaluator_skips_versions_and_counts_them(tmp_path):
    run, evaluator = start(tmp_path, config_with("run.max_pending_evals=1"), hold=True)
    run.trainer.train_round()
    run.submit_evaluation()
    run.trainer.train_round()
    run.submit_evaluation()
    assert [v.version for v in evaluator.submitted] == [1] and run.state.skipped_evals == 1
    evaluator.release(1)
    run.observe_finished()
    run.submit_evaluation()
    assert [v.version for v in evaluator.submitted] == [1, 2]


class ReleasingEvaluator(ScriptedEvaluator):
    """Holds every version until the learner has polled it ``polls`` times: a slow evaluator."""

    def __init__(self, files: RunFiles, polls: int = 3, **options):
        super().__init__(files, hold=True, **options)
        self.polls_left, self.polls = {}, polls

    def submit(self, version: WeightsVersion, weights, finished=None, top_up=0) -> None:
        super().submit(version, weights, finished, top_up)
        self.polls_left[version.version] = self.polls

    def poll(self) -> list[Evaluation]:
        for version in list(self.pending):
            self.polls_left[version] -= 1
            if self.polls_left[version] <= 0 and version not in self.ready:
                self.ready.append(version)
        return super().poll()


def train_with_a_slow_evaluator(tmp_path, config) -> tuple[Run, ReleasingEvaluator, dict]:
    made = {}

    def factory(_config, files, _spec):
        made["evaluator"] = ReleasingEvaluator(files)
        return made["evaluator"]

    run = Run(config, tmp_path / "run", resume=False, source=synthetic_source(), evaluator_factory=factory)
    run.train()
    summary = run.finish()
    run.close()
    return run, made["evaluator"], summary


def test_waiting_for_the_evaluator_evaluates_every_version_instead_of_skipping(tmp_path):
    config = config_with("run.max_pending_evals=1", "run.wait_for_evaluator=true", "run.max_steps=8")
    run, evaluator, summary = train_with_a_slow_evaluator(tmp_path, config)
    assert [(v.version, v.step) for v in evaluator.submitted] == [(1, 2), (2, 4), (3, 6), (4, 8)]
    assert observed(run) == [1, 2, 3, 4] and summary["skipped_evaluations"] == 0
    assert summary["eval_handoff_seconds"] > 0.0


def test_a_switch_decided_while_waiting_drops_the_stage_one_version_in_hand(tmp_path):
    config = config_with("run.max_pending_evals=1", "run.wait_for_evaluator=true", "run.max_steps=10",
                         "controller.force_switch_at_eval=1", "controller.stage_two_max_steps=100")
    run, evaluator, _ = train_with_a_slow_evaluator(tmp_path, config)
    submitted = [(v.version, v.stage) for v in evaluator.submitted]
    assert submitted[:2] == [(1, 1), (2, 2)]  # the weights trained while v1 was evaluated were not sent
    assert run.state.skipped_evals == 0


def test_the_run_trains_to_its_step_budget_and_waits_for_the_last_evaluation(tmp_path):
    run, evaluator = start(tmp_path, config_with("run.max_steps=6", "eval.eval_every=2"))
    run.train()
    summary = run.finish()
    run.close()
    assert run.trainer.step == 6
    # every second round (step 4), then the budget's own step, which no round submitted
    assert [(v.version, v.step) for v in evaluator.submitted] == [(1, 4), (2, 6)]
    assert observed(run) == [1, 2]
    assert summary["steps"] == 6 and summary["evaluations"] == len(evaluator.submitted)
    assert (summary["device"], summary["precision"]) == ("cpu", run.trainer.precision)
    assert len(read_jsonl(run.files.train_log)) == 3
    assert run.files.best.is_file()


def test_a_forced_switch_reloads_the_chosen_version_and_scales_the_batch(tmp_path):
    config = config_with("controller.force_switch_at_eval=2", "run.max_steps=10",
                         "controller.stage_two_max_steps=4")
    run, evaluator = start(tmp_path, config, successes=lambda version: 3 if version == 1 else 0)
    run.train()
    run.finish()
    run.close()
    switch = next(r for r in run.controller.history if r["decision"]["action"] == "switch_to_stage_two")
    assert switch["decision"]["trigger"] == Trigger.FORCED and switch["decision"]["reload_version"] == 1
    assert run.trainer.stage == 2 and run.trainer.batch_size == round(8 * 0.8)
    assert run.state.stage_two_start == 4
    assert run.trainer.step == 8  # four stage-two steps after the switch at step 4
    stage_two = [v for v in evaluator.submitted if v.stage == 2]
    assert stage_two and all(v.step > 4 for v in stage_two)
    assert load_checkpoint(run.files.latest)["stage"] == 2


def test_resume_feeds_finished_evaluations_and_resubmits_lost_ones(tmp_path):
    run, evaluator = start(tmp_path, config_with(), hold=True)
    for _ in range(2):
        run.trainer.train_round()
        run.submit_evaluation(force=True)
    run.trainer.save(run.files.latest)
    evaluator.release(1)
    evaluator.poll()  # version 1 finished and was logged, but the driver died before observing it
    run.save_state()
    run.close()

    kept = JsonlAppender(run.files.eval_episodes_log)  # version 2 had played seed 1 when the run died
    kept.append({"version": 2, "seed": 1, "result": {"seed": 1, "success": True}})
    kept.append({"version": 1, "seed": 0, "result": {"seed": 0, "success": False}})

    resumed, evaluator = start(tmp_path, config_with(), resume=True)
    resumed.drop_rounds_after_checkpoint()
    resumed.resubmit_unfinished()
    assert [v.version for v in evaluator.submitted] == [2]  # lost with the evaluator: evaluated again
    assert evaluator.finished_before[2] == {1: {"seed": 1, "success": True}}  # but not its finished seed
    resumed.observe_finished()
    assert observed(resumed) == [1, 2]
    assert resumed.state.sessions == 2
    assert read_jsonl(resumed.files.eval_episodes_log) == [  # version 1's episode is in eval.jsonl: dropped
        {"version": 2, "seed": 1, "result": {"seed": 1, "success": True}}]


# A two-evaluation window judged without error bars: equal rates are a plateau, a rise of 0.1 is not.
DECIDES_AT_TWO = ("controller.rule=trend", "controller.window=2", "controller.min_evals=2",
                  "controller.trend_z=0", "controller.min_rise=0.1",
                  f"controller.confirm_episodes={EPISODES}")


def evaluate_versions(run: Run, evaluator: ScriptedEvaluator, count: int) -> None:
    for _ in range(count):
        run.trainer.train_round()
        run.submit_evaluation(force=True)
    evaluator.release(*range(1, count + 1))
    run.observe_finished()


def test_a_plateau_is_confirmed_on_the_top_up_before_the_switch(tmp_path):
    run, evaluator = start(tmp_path, config_with(*DECIDES_AT_TWO, "run.max_steps=100"), hold=True,
                           top_up_successes=lambda version: 1)
    evaluate_versions(run, evaluator, 3)
    assert observed(run) == [1]  # version 2 would end the stage: it waits for its top-up, 3 behind it
    assert evaluator.top_ups == [(2, EPISODES)] and run.files.version(2).is_file()
    run.observe_finished()
    assert evaluator.top_ups == [(2, EPISODES)]  # asked for once
    evaluator.release(2)
    run.observe_finished()
    assert observed(run) == [1, 2, 3]
    switch = run.controller.history[1]
    assert switch["decision"]["action"] == "switch_to_stage_two"
    assert switch["decision"]["trigger"] == Trigger.PLATEAU
    assert (switch["result"]["successes"], switch["result"]["episodes"]) == (2, 2 * EPISODES)
    assert run.finish()["confirmations"] == {"asked": 1, "upheld": 1}
    run.close()
    pooled = evaluations_by_version(read_jsonl(run.files.eval_log))
    assert [r["seed"] for r in pooled[2].results] == list(range(2 * EPISODES))
    assert pooled[2].top_up_episodes == EPISODES and pooled[3].top_up_episodes == 0


def test_a_top_up_that_shows_a_rise_overturns_the_plateau(tmp_path):
    run, evaluator = start(tmp_path, config_with(*DECIDES_AT_TWO), hold=True,
                           top_up_successes=lambda version: EPISODES)
    evaluate_versions(run, evaluator, 3)
    evaluator.release(2)
    run.observe_finished()
    decision = run.controller.history[1]["decision"]
    assert decision["action"] == "continue" and run.controller.stage == 1
    assert evaluator.top_ups == [(2, EPISODES), (3, EPISODES)]  # 3 (1/3 after 4/6) now looks like a drop
    assert run.confirmations() == {"asked": 1, "upheld": 0}
    run.close()


def test_resume_asks_again_for_a_top_up_a_kill_interrupted_keeping_its_played_episodes(tmp_path):
    run, evaluator = start(tmp_path, config_with(*DECIDES_AT_TWO), hold=True)
    evaluate_versions(run, evaluator, 2)
    assert evaluator.top_ups == [(2, EPISODES)]
    JsonlAppender(run.files.eval_episodes_log).append(
        {"version": 2, "seed": EPISODES, "result": {"seed": EPISODES, "success": True}})
    run.trainer.save(run.files.latest)
    run.save_state()
    run.close()

    resumed, evaluator = start(tmp_path, config_with(*DECIDES_AT_TWO), resume=True, hold=True)
    resumed.drop_rounds_after_checkpoint()
    resumed.resubmit_unfinished()
    assert evaluator.submitted == []  # both evaluations are in eval.jsonl
    resumed.observe_finished()
    assert evaluator.top_ups == [(2, EPISODES)]
    assert evaluator.finished_before[2] == {EPISODES: {"seed": EPISODES, "success": True}}
    assert observed(resumed) == [1]
    resumed.close()


def test_resume_redoes_a_switch_that_a_kill_interrupted(tmp_path):
    config = config_with("controller.force_switch_at_eval=1")
    run, _ = start(tmp_path, config, hold=True)
    run.trainer.train_round()
    run.trainer.save(run.files.version(1))
    run.state.submitted = [1]
    decision = run.controller.observe(Evaluation(
        version=1, step=run.trainer.step, stage=1, successes=1, episodes=3, success_rate=1 / 3, ci_low=0.0,
        ci_high=1.0, wall_seconds=1.0, episodes_per_second=3.0, actor_deaths=0).result())
    assert decision.action == "switch_to_stage_two"
    run.trainer.train_round()  # what the killed driver did: stage one went on, and latest.pt with it
    run.trainer.save(run.files.latest)
    run.save_state()
    run.close()

    resumed, _ = start(tmp_path, config, resume=True, hold=True)
    assert resumed.trainer.stage == 2 and resumed.trainer.batch_size == decision.batch_size
    assert resumed.trainer.step == 4  # the run's step stands; only the weights go back
    reloaded = load_checkpoint(resumed.files.version(1))["model"]
    for name, value in resumed.trainer.policy.state_dict().items():
        assert torch.equal(value, reloaded[name]), name
    assert load_checkpoint(resumed.files.latest)["stage"] == 2


def switch_one_round_behind(tmp_path, config) -> Run:
    """Version 1 (step 2) is observed after one more stage-one round: the switch is decided at step 2,
    and stage two's training begins at step 4."""
    run, evaluator = start(tmp_path, config, hold=True)
    run.trainer.train_round()
    run.submit_evaluation(force=True)
    run.trainer.train_round()
    evaluator.release(1)
    return run


def test_a_kill_before_stage_twos_first_decision_keeps_where_stage_two_began(tmp_path):
    config = config_with("controller.force_switch_at_eval=1", "controller.stage_two_max_steps=4")
    run = switch_one_round_behind(tmp_path, config)
    run.observe_finished()
    assert run.controller.stage == 2 and run.state.stage_two_start == 4
    run.close()  # killed before any stage-two evaluation: the log's origin is the decision's step, 2

    resumed, _ = start(tmp_path, config, resume=True, hold=True)
    at_six = EvalResult(version=2, step=6, stage=2, successes=1, episodes=EPISODES)
    assert resumed.controller.preview(at_six).action == "continue"  # 2 steps of 4, not 4 of 4
    at_eight = dataclasses.replace(at_six, step=8)
    assert resumed.controller.preview(at_eight).trigger == Trigger.STEP_BUDGET
    assert resumed.stage_step_limit() == 8
    resumed.close()


def test_the_switch_records_where_stage_two_began_before_saving_its_weights(tmp_path, monkeypatch):
    run = switch_one_round_behind(tmp_path, config_with("controller.force_switch_at_eval=1"))
    save = run.trainer.save

    def killed_at_latest(path):
        if path == run.files.latest:
            raise KeyboardInterrupt
        return save(path)

    monkeypatch.setattr(run.trainer, "save", killed_at_latest)
    with pytest.raises(KeyboardInterrupt):
        run.observe_finished()
    assert RunState.load(run.files.state).stage_two_start == 4
    run.close()


def test_the_run_state_round_trips_and_refuses_a_damaged_file(tmp_path):
    from common.run_files import RunDirError

    path = tmp_path / "state.json"
    state = RunState(version=3, submitted=[1, 3], skipped_evals=1, rounds=7, sessions=2, stage_two_start=40,
                     timing={"wall_seconds": 5.0})
    state.save(path)
    assert RunState.load(path) == state
    assert RunState.load(tmp_path / "absent.json") == RunState()
    path.write_text(json.dumps({"version": 1})[:-3])
    with pytest.raises(RunDirError, match="state.json is damaged"):
        RunState.load(path)


def test_resume_of_a_run_with_a_damaged_config_is_one_line_and_exit_2(tmp_path, capsys):
    from common.cli import run_cli
    from learner import main as learner_main

    RunFiles(tmp_path).config.write_text('{"run": {"seed": 0')
    assert run_cli(learner_main.main, ["--resume", str(tmp_path)]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: ") and "config.json is damaged" in error and len(error.splitlines()) == 1


def test_a_round_is_one_plain_line_with_the_stage_budget_and_an_eta_in_a_log():
    from io import StringIO

    from learner.progress import RoundProgress
    from learner.trainer import RoundStats

    log = StringIO()
    progress = RoundProgress(log, terminal=False)
    progress.round(RoundStats(100, 1, 64, 100, 0.5, 0.25, 640.0, seconds=10.0), limit=1000)
    progress.message("[learner] eval v1 step 100 stage 1: success 0.00")
    line = progress.round(RoundStats(200, 1, 64, 100, 0.4, None, 640.0, seconds=10.0), limit=1000)
    lines = log.getvalue().splitlines()
    assert len(lines) == 3 and lines[2] == line
    assert line.startswith("[learner] step 200/1000 stage 1: train loss 0.4000, val loss n/a, 640 samples/s")
    minutes, seconds = line.split("ETA ")[1].split()[0].split(":")
    assert 0 < int(minutes) * 60 + int(seconds) < 24 * 3600


def test_on_a_terminal_a_round_redraws_one_bar_over_the_stage_budget():
    from io import StringIO

    from learner.progress import RoundProgress
    from learner.trainer import RoundStats

    screen = StringIO()
    progress = RoundProgress(screen, terminal=True)
    progress.round(RoundStats(100, 1, 64, 100, 0.5, 0.25, 640.0, seconds=10.0), limit=1000)
    shown = progress.round(RoundStats(300, 1, 64, 100, 0.4, 0.2, 640.0, seconds=10.0), limit=1000)
    progress.close()
    assert "300/1000" in shown and "train loss 0.4000" in shown
    assert "\n" not in screen.getvalue().rstrip("\n")  # redrawn in place, one line
