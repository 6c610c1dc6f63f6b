"""The asynchronous evaluator on a real Ray cluster with real PickCube-v0 env actors."""

import json
import os
import signal
import time
from pathlib import Path

import pytest

from common.checkpoint import state_dict_to_numpy
from common.contracts import Evaluation, PolicySpec, WeightsVersion
from common.jsonl import read_jsonl
from common.policy import PolicyConfig, build_policy
from evaluator.config import EvalConfig
from evaluator.history import evaluations_by_version, with_top_up
from evaluator.service import Evaluator, EvaluatorError

PICKCUBE_STATE_DIM = 27  # qpos 9, qvel 9, base, tcp and goal positions 3 each
ENV_CONFIG = {"task": "PickCube-v0", "sim_device": "cpu", "n_points": 64}


def policy_spec_and_weights():
    config = PolicyConfig(backbone="pointnet")
    policy = build_policy(config, PICKCUBE_STATE_DIM, [-1.0] * 8, [1.0] * 8)
    spec = PolicySpec.of(config, PICKCUBE_STATE_DIM, [-1.0] * 8, [1.0] * 8)
    return spec, state_dict_to_numpy(policy.state_dict())


def seeds_of(summary):
    return sorted(result["seed"] for result in summary.results)


@pytest.mark.slow
def test_every_seed_once_per_version_and_history_written(ray_cluster, tmp_path):
    spec, weights = policy_spec_and_weights()
    config = EvalConfig(episodes=4, num_actors=2, max_episode_steps=3, seed_base=50)
    # What a resumed run finds: an earlier session's record, then a line its kill cut short.
    (tmp_path / "eval.jsonl").write_text(json.dumps({"version": 0, "episodes": 4}) + '\n{"version": 9, "epi')
    evaluator = Evaluator(config, ENV_CONFIG, spec, history_path=tmp_path / "eval.jsonl")
    try:
        evaluator.submit(WeightsVersion(1, 10, 1), weights)
        evaluator.submit(WeightsVersion(2, 20, 1), weights)
        summaries = {summary.version: summary for summary in evaluator.wait(timeout=300)}
        evaluator.submit(WeightsVersion(2, 20, 1), weights, top_up=3)  # a confirmation of version 2
        (top_up,) = evaluator.wait(timeout=300)
    finally:
        evaluator.close()
    assert set(summaries) == {1, 2}
    for summary in summaries.values():
        assert seeds_of(summary) == [50, 51, 52, 53] and not summary.is_top_up
        assert all(result["steps"] == 3 for result in summary.results)
        assert 0.0 <= summary.ci_low <= summary.success_rate <= summary.ci_high <= 1.0
    assert top_up.is_top_up and seeds_of(top_up) == [54, 55, 56] and top_up.version == 2
    history = read_jsonl(tmp_path / "eval.jsonl")
    assert sorted(record["version"] for record in history) == [0, 1, 2, 2]
    assert json.loads((tmp_path / "eval.jsonl").read_text().splitlines()[0])["episodes"] == 4
    pooled = evaluations_by_version(history[1:])  # the earlier session's stub is not a full record
    assert seeds_of(pooled[2]) == list(range(50, 57)) and pooled[2].top_up_episodes == 3
    assert seeds_of(pooled[1]) == [50, 51, 52, 53] and pooled[1].top_up_episodes == 0


def kill_an_actor_mid_evaluation(evaluator, ray):
    """SIGKILL the process of one env actor while its episodes run."""
    pid = ray.get(evaluator.actors[0].pid.remote())
    time.sleep(1.0)
    os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
def test_killed_actor_is_restarted_and_its_seed_rerun(ray_cluster, tmp_path):
    spec, weights = policy_spec_and_weights()
    config = EvalConfig(episodes=6, num_actors=2, max_episode_steps=25, seed_base=7, max_actor_restarts=2)
    evaluator = Evaluator(config, ENV_CONFIG, spec, history_path=tmp_path / "eval.jsonl")
    try:
        evaluator.submit(WeightsVersion(1, 1, 1), weights)
        kill_an_actor_mid_evaluation(evaluator, ray_cluster)
        (summary,) = evaluator.wait(timeout=600)
    finally:
        evaluator.close()
    assert seeds_of(summary) == list(range(7, 13))
    assert summary.actor_deaths >= 1 and evaluator.total_deaths >= 1


@pytest.mark.slow
def test_an_actor_killed_between_versions_is_replaced_and_charged_to_no_seed(ray_cluster):
    """The one env actor is SIGKILLed while idle after version 1: version 2 still runs every seed, on
    its replacement, and the death is counted for the evaluator but not as one of version 2's."""
    spec, weights = policy_spec_and_weights()
    config = EvalConfig(episodes=2, num_actors=1, max_episode_steps=3, max_actor_restarts=1)
    evaluator = Evaluator(config, ENV_CONFIG, spec)
    try:
        evaluator.submit(WeightsVersion(1, 1, 1), weights)
        (first,) = evaluator.wait(timeout=300)
        pid = ray_cluster.get(evaluator.actors[0].pid.remote())
        os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 300
        while pid in eval_worker_pids() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pid not in eval_worker_pids(), "the killed env actor's process is still there"
        evaluator.submit(WeightsVersion(2, 2, 1), weights)
        (second,) = evaluator.wait(timeout=300)
    finally:
        evaluator.close()
    assert first.actor_deaths == 0 and seeds_of(second) == seeds_of(first)
    assert second.actor_deaths == 0 and evaluator.total_deaths == 1


@pytest.mark.slow
def test_an_actor_that_keeps_dying_fails_the_evaluation_clearly(ray_cluster):
    spec, weights = policy_spec_and_weights()
    config = EvalConfig(episodes=4, num_actors=1, max_episode_steps=25, max_actor_restarts=0)
    evaluator = Evaluator(config, ENV_CONFIG, spec)
    try:
        evaluator.submit(WeightsVersion(1, 1, 1), weights)
        kill_an_actor_mid_evaluation(evaluator, ray_cluster)
        with pytest.raises(EvaluatorError, match="died 1 times"):
            evaluator.wait(timeout=300)
    finally:
        evaluator.close()


@pytest.mark.slow
def test_an_actor_whose_constructor_fails_fails_the_evaluation_with_the_cause(ray_cluster):
    """EvalWorker's constructor refuses the env config: no retries, and the error names the cause."""
    spec, weights = policy_spec_and_weights()
    bad_env = {**ENV_CONFIG, "task": "NoSuchTask-v0"}
    evaluator = Evaluator(EvalConfig(episodes=1, num_actors=1), bad_env, spec)
    try:
        evaluator.submit(WeightsVersion(1, 1, 1), weights)
        with pytest.raises(EvaluatorError, match="constructor failed: .*unknown task 'NoSuchTask-v0'"):
            evaluator.wait(timeout=300)
    finally:
        evaluator.close()
    assert evaluator.total_deaths == 0


def eval_worker_pids(raylet: int | None = None) -> set[int]:
    """Processes that host an EvalWorker now (Ray names them after the actor class); with ``raylet``,
    only that raylet's workers (the other pytest worker runs env actors of its own cluster)."""
    pids = set()
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and (entry / "cmdline").read_bytes().startswith(b"ray::EvalWorker") \
                    and (raylet is None or parent_pid(int(entry.name)) == raylet):
                pids.add(int(entry.name))
        except OSError:
            continue
    return pids


def parent_pid(pid: int) -> int:
    """From /proc/PID/stat, whose second field (the name, in parentheses) may hold spaces."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat[stat.rindex(")") + 2:].split()[1])


@pytest.mark.slow
def test_a_restarted_actor_that_dies_before_its_first_episode_is_counted(ray_cluster):
    """Killed once mid-episode, then again as soon as its replacement appears: two deaths, over the limit
    of one, fail the evaluation with the count (the second death went uncounted and the run hung)."""
    spec, weights = policy_spec_and_weights()
    config = EvalConfig(episodes=4, num_actors=1, max_episode_steps=25, max_actor_restarts=1)
    earlier = eval_worker_pids()  # actors of earlier tests that may still be exiting
    evaluator = Evaluator(config, ENV_CONFIG, spec)
    try:
        evaluator.submit(WeightsVersion(1, 1, 1), weights)
        first = ray_cluster.get(evaluator.actors[0].pid.remote())
        raylet = parent_pid(first)  # the replacement is started by the same raylet
        time.sleep(1.0)
        os.kill(first, signal.SIGKILL)
        deadline = time.monotonic() + 300
        while not (replacements := eval_worker_pids(raylet) - earlier - {first}) and \
                time.monotonic() < deadline:
            time.sleep(0.05)
        assert replacements, "the pool did not replace the killed env actor"
        for pid in replacements:
            os.kill(pid, signal.SIGKILL)
        with pytest.raises(EvaluatorError, match="died 2 times"):
            evaluator.wait(timeout=300)
    finally:
        evaluator.close()
    assert evaluator.total_deaths == 2


@pytest.mark.slow
def test_an_episode_past_its_time_limit_has_its_actor_killed_and_a_seed_that_always_overruns_fails(
        ray_cluster):
    """A 200-step episode takes seconds, so with a 0.05 s limit every try overruns, as a hung simulator
    would: the actor running it is killed (its process goes), the seed runs again on a replacement,
    and the second overrun, over max_actor_restarts = 1, fails the evaluation naming the limit."""
    spec, weights = policy_spec_and_weights()
    config = EvalConfig(episodes=1, num_actors=1, max_episode_steps=200, max_actor_restarts=1,
                        episode_time_limit_s=0.05)
    evaluator = Evaluator(config, ENV_CONFIG, spec)
    try:
        first = ray_cluster.get(evaluator.actors[0].pid.remote())
        evaluator.submit(WeightsVersion(1, 1, 1), weights)
        with pytest.raises(EvaluatorError, match="died 2 times running seed 100000 .* no answer within "
                           "its 0.05 s time limit, so taken for hung"):
            evaluator.wait(timeout=600)
        deadline = time.monotonic() + 300
        while first in eval_worker_pids() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert first not in eval_worker_pids(), "the overrunning env actor's process is still there"
    finally:
        evaluator.close()
    assert evaluator.total_deaths == 2


@pytest.mark.slow
def test_pool_grows_while_the_cluster_has_room(ray_cluster):
    spec, weights = policy_spec_and_weights()
    config = EvalConfig(episodes=2, num_actors=1, max_actors=8, max_episode_steps=2)
    evaluator = Evaluator(config, ENV_CONFIG, spec)
    try:
        ray_cluster.get(evaluator.actors[0].pid.remote())
        free_cpus = int(ray_cluster.available_resources().get("CPU", 0))
        added = evaluator.grow_to_fit()
        assert added == min(7, free_cpus) and len(evaluator.actors) == 1 + added
        assert added >= 1
        evaluator.submit(WeightsVersion(1, 1, 1), weights)
        (summary,) = evaluator.wait(timeout=300)
        assert summary.episodes == 2
    finally:
        evaluator.close()


class _ActionLog:
    """The env as an episode sees it, with every observation it returns and every action it takes."""

    def __init__(self, env):
        self.env, self.observations, self.actions = env, [], []

    def reset(self, **kwargs):
        observation, info = self.env.reset(**kwargs)
        self.observations.append(observation)
        return observation, info

    def step(self, action):
        self.actions.append(action.copy())
        observation, *rest = self.env.step(action)
        self.observations.append(observation)
        return observation, *rest

    def close(self):
        self.env.close()


def test_an_env_worker_acts_with_a_fresh_temporal_ensemble_each_episode():
    """A chunking policy in a real PickCube-v0 env worker: its first action is the first of its first
    chunk, later ones are ensembles (not the single-observation action), and an episode replayed on the
    same seed acts the same (no chunk carries over from the episode before)."""
    import numpy as np
    import torch

    from actors.env_actor import EvalWorker

    torch.manual_seed(0)
    config = PolicyConfig(backbone="pointnet", action_chunk=4, chunk_ensemble_m=0.0)
    policy = build_policy(config, PICKCUBE_STATE_DIM, [-1.0] * 8, [1.0] * 8)
    with torch.no_grad():
        policy.head.mlp[-1].weight.mul_(100.0)  # actions far enough from 0 to tell the chunk entries apart
    spec = PolicySpec.of(config, PICKCUBE_STATE_DIM, [-1.0] * 8, [1.0] * 8)
    worker = EvalWorker(ENV_CONFIG, spec, max_episode_steps=6)
    assert worker.start()[1] is None
    log = worker.env = _ActionLog(worker.env)
    try:
        weights = [state_dict_to_numpy(policy.state_dict())]
        first = worker.run_episode(0, weights, seed=5)
        second = worker.run_episode(0, weights, seed=5)
    finally:
        worker.close()
    assert first["steps"] == second["steps"] == 6 and first["episode_return"] == second["episode_return"]
    np.testing.assert_array_equal(np.stack(log.actions[:6]), np.stack(log.actions[6:]))
    alone = [policy.act_on(observation) for observation in log.observations[:6]]
    np.testing.assert_allclose(log.actions[0], alone[0], rtol=1e-5, atol=1e-6)
    assert not np.allclose(log.actions[3], alone[3], atol=1e-3)


def scripted_evaluation(version: int, seeds: range, successes: int, top_up: bool = False) -> Evaluation:
    results = [{"seed": seed, "success": seed - seeds.start < successes} for seed in seeds]
    return Evaluation(version=version, step=10 * version, stage=1, successes=successes, episodes=len(seeds),
                      success_rate=successes / len(seeds), ci_low=0.0, ci_high=1.0, wall_seconds=2.0,
                      episodes_per_second=len(seeds) / 2.0, actor_deaths=0, results=results,
                      top_up_episodes=len(seeds) if top_up else 0)


def test_a_top_up_pools_into_its_own_version_once_and_an_orphan_is_left_out():
    first, second = scripted_evaluation(1, range(4), 1), scripted_evaluation(2, range(4), 2)
    top_up = scripted_evaluation(2, range(4, 8), 4, top_up=True)
    orphan = scripted_evaluation(3, range(4, 8), 1, top_up=True)
    pooled = evaluations_by_version([e.to_dict() for e in (first, top_up, second, orphan)])
    assert sorted(pooled) == [1, 2] and pooled[1] == first
    assert (pooled[2].successes, pooled[2].episodes, pooled[2].top_up_episodes) == (6, 8, 4)
    assert [r["seed"] for r in pooled[2].results] == list(range(8)) and pooled[2].episodes_per_second == 2.0
    with pytest.raises(ValueError, match="one top-up per evaluation"):
        with_top_up(pooled[2], top_up)
    with pytest.raises(ValueError, match="cannot extend version 1"):
        with_top_up(first, top_up)


def test_a_finished_evaluation_leaves_the_kept_episodes_of_another_one_in_the_same_file(tmp_path):
    from common.jsonl import JsonlAppender
    from evaluator.main import episodes_log, finish_episodes_log

    log = episodes_log(str(tmp_path / "eval.json"))
    ours, theirs = {"checkpoint_sha256": "a"}, {"checkpoint_sha256": "b"}
    appender = JsonlAppender(log)
    for key, seed in ((ours, 1), (theirs, 1), (ours, 2), (theirs, 5)):
        appender.append({"key": key, "seed": seed, "result": {"success": True}})
    assert finish_episodes_log(log, [ours]) == 2
    assert [(record["key"], record["seed"]) for record in read_jsonl(log)] == [(theirs, 1), (theirs, 5)]
    assert finish_episodes_log(log, [theirs]) == 0
    assert not log.exists()
    assert finish_episodes_log(log, [ours]) == 0  # nothing kept at all: nothing to do
