"""Each soft-body task with an expert, through the service on the CPU path: the first 30 steps of a
scripted demo recorded into shards (no clipped step), a few training steps through ``learner.main`` as a
user runs it, one evaluation episode.

The demos are recorded by ``actors.record``: one simulation gives the transitions of ``actors.generate``
+ ``actors.convert``, as ``tests/test_record.py`` checks, where the two would simulate every step twice.
A step of these three tasks costs 2-3.5 s here on a busy machine (Pour-v0 1.9 s, Hang-v0 2.0 s,
Excavate-v0 3.5 s, ``benchmarks.mpm_grid``), so a whole demo per task would still be 5-10 minutes; these
tests run beside the rest of the suite (``ALONGSIDE_UNITS`` in conftest.py).
The experts' success and the conversion of each task's generated demos are measured in docs/experts.md
and docs/results.md; a whole Fill-v0 demo's generation and conversion are tested in
``tests/test_fill_expert.py``. The plans of Excavate-v0 and Pour-v0 are also checked without physics.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import torch
from test_learner_main import REPO, learner

from common.data.shards import open_dataset
from common.jsonl import read_jsonl
from common.run_files import RunFiles

SMALL_SOFT_BODY_RUN = [
    "--set", "run.torch_threads=1", "--set", "run.max_steps=20", "--set", "trainer.updates_per_round=10",
    "--set", "trainer.batch_size=8", "--set", "trainer.validation_batch_size=8",
    "--set", "controller.stage_one_max_steps=20", "--set", "data.generate_episodes=0",
    "--set", "eval.episodes=1", "--set", "eval.eval_every=2", "--set", "eval.max_episode_steps=3",
    "--set", "eval.num_actors=1", "--set", "env.sim_device=cpu", "--set", "env.n_points=256",
    "--set", "metrics.enabled=false",
]


# Each expert's shortest successful demo among its measured unseen seeds (docs/experts.md), of which the
# test records the first RECORDED_STEPS steps (kept with --keep-failed). Whole, the Pour-v0, Excavate-v0
# and Hang-v0 demos (230, 156 and 160 steps) took 1,954 s, 1,163 s and 426 s of a suite run of 3,552 s
# on 2 cores, which CI must finish in 45 minutes. The test is about the task's path through the service:
# the experts' success is measured in docs/experts.md, the plan tests below check the Excavate-v0 and
# Pour-v0 plans' reach on 10 seeds without physics, and test_fill_expert.py runs a whole soft-body
# expert episode to success.
RECORDED_DEMO_SEEDS = {"Hang-v0": 3005, "Excavate-v0": 7003, "Pour-v0": 8005}
RECORDED_STEPS = 30


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(RECORDED_DEMO_SEEDS))
def test_a_soft_body_task_trains_from_a_recorded_expert_demo(task, tmp_path):
    """The first steps of an expert demo recorded into shards, no clipped step -> GP2E training through
    learner.main -> one evaluation episode."""
    shards, run_dir = tmp_path / "shards", tmp_path / "run"
    seed = RECORDED_DEMO_SEEDS[task]
    recorded = subprocess.run(
        [sys.executable, "-m", "actors.record", "--task", task, "--episodes", "1", "--seed", str(seed),
         "--max-steps", str(RECORDED_STEPS), "--keep-failed", "--out", str(shards), "--workers", "1",
         "--n-points", "256", "--frame", "ee", "--sim-device", "cpu"],
        cwd=REPO, capture_output=True, text=True, timeout=3600)
    assert recorded.returncode == 0, recorded.stderr[-3000:]
    kept = re.search(r"recorded (\d+) episodes .* excluded (\d+), .* clipped steps (\d+);", recorded.stdout)
    assert kept and kept.groups() == ("1", "0", "0"), recorded.stdout[-3000:]
    assert f"kept unsuccessful episode {seed} (--keep-failed): no success within {RECORDED_STEPS} steps" \
        in recorded.stdout
    dataset = open_dataset(shards)
    assert dataset.meta.task == task and dataset.meta.control_mode == "pd_joint_delta_pos"
    assert [episode.n_transitions for episode in dataset.episodes()] == [RECORDED_STEPS]
    result = learner("--run-dir", str(run_dir), "--set", f"env.task={task}", "--set", f"data.shards={shards}",
                     *SMALL_SOFT_BODY_RUN, timeout=3600)
    assert result.returncode == 0, result.stderr[-3000:]
    _assert_trained_and_evaluated(run_dir, task)


def _assert_trained_and_evaluated(run_dir, task: str) -> None:
    """The small run trained its 20 steps, evaluated on the first evaluation seed only, and chose a
    best checkpoint of this task."""
    steps = [record["step"] for record in read_jsonl(RunFiles(run_dir).train_log)]
    assert steps and max(steps) == 20
    evaluations = read_jsonl(RunFiles(run_dir).eval_log)
    assert evaluations and all([r["seed"] for r in e["results"]] == [100_000] for e in evaluations)
    summary = json.loads(RunFiles(run_dir).summary.read_text())
    best = torch.load(run_dir / summary["best_checkpoint"], weights_only=True)
    assert best["metadata"]["env"]["task"] == task


def _planning_env(task: str):
    """The task's env in the experts' control mode, without observations: for plans checked by IK only."""
    from common.envs import EnvConfig
    from common.envs.factory import make_raw_env

    env = make_raw_env(EnvConfig(task=task, control_mode="pd_joint_pos", sim_device="cpu"), obs_mode="none")
    yield env
    env.close()


@pytest.fixture(scope="module")
def excavate_env():
    yield from _planning_env("Excavate-v0")


@pytest.mark.slow
def test_the_excavate_plan_stays_within_reach_on_ten_seeds(excavate_env):
    """The Excavate-v0 plan up to the pour-back, IK only (no physics step), on 10 resets: a pose out of
    the arm's reach ends an episode after minutes of simulation (over the box centre it did for 5 of
    seeds 4000-4009). The plan must also leave time to pour and settle, keep the joint steps that make
    the demos convert unclipped, and lift the whole bucket above the success height."""
    from actors.experts.excavate import (
        BOX_INNER_HALF_WIDTH,
        LIFT_HEIGHT,
        ExcavateExpert,
        _lip,
        _mesh_offsets_from_lip,
    )
    from actors.experts.motion import MAX_JOINT_STEP, ArmIK

    env, expert = excavate_env, ExcavateExpert()
    for seed in range(4000, 4010):
        env.reset(seed=seed)
        ik = ArmIK(env, "bucket")
        start = ik.arm_qpos
        scoop, curled = _plan_step(expert.scoop(env, ik, ik.link_pose()))
        lift, top = _plan_step(expert.lift(ik, curled))
        joints = np.array([start, *scoop, *lift])
        assert len(joints) < 200, (seed, len(joints))  # of the 250-step episode
        assert np.abs(np.diff(joints, axis=0)).max() <= MAX_JOINT_STEP + 1e-9, seed
        assert abs(_lip(top)[0]) < BOX_INNER_HALF_WIDTH and abs(_lip(top)[1]) < BOX_INNER_HALF_WIDTH
        bucket = _mesh_offsets_from_lip(env.unwrapped, top.q) + _lip(top)
        assert bucket[:, 2].min() > LIFT_HEIGHT, (seed, bucket[:, 2].min())


@pytest.mark.slow
def test_the_excavate_drag_stops_once_the_bucket_holds_the_target_and_its_surplus(excavate_env):
    """Without physics the bucket stays empty and the drag runs its whole length; a bucket that reports
    itself full after three drag poses ends the drag there and curls from the pose it reached."""
    from actors.experts.excavate import ExcavateExpert
    from actors.experts.motion import ArmIK

    env, expert = excavate_env, ExcavateExpert()
    env.reset(seed=4000)
    ik = ArmIK(env, "bucket")
    whole, _ = _plan_step(expert.scoop(env, ik, ik.link_pose()))

    base = env.unwrapped
    checks = iter(range(1_000_000))
    full = np.arange(base.target_num + int(expert.fill_surplus))
    base.particles_inside_bucket = lambda: full if next(checks) >= 3 else full[:0]
    try:
        env.reset(seed=4000)
        ik = ArmIK(env, "bucket")
        cut, curled = _plan_step(expert.scoop(env, ik, ik.link_pose()))
    finally:
        del base.particles_inside_bucket
    assert next(checks) == 4  # three poses dragged, the fourth check found the bucket full
    assert len(whole) - len(cut) >= 4  # the rest of the 5 cm drag (9 poses of 6 mm) was not taken
    np.testing.assert_allclose(np.asarray(cut[-1]), ik.solve(curled), atol=1e-6)


def _plan_step(actions):
    """The actions of one step of an expert's plan and the commanded pose it returns at its end."""
    taken = []
    while True:
        try:
            taken.append(np.asarray(next(actions)))
        except StopIteration as stop:
            return taken, stop.value


@pytest.fixture(scope="module")
def pour_env():
    yield from _planning_env("Pour-v0")


@pytest.mark.slow
def test_the_pour_plan_tilts_along_the_closing_line_within_reach_on_ten_seeds(pour_env):
    """The Pour-v0 plan, IK only, with the beaker reporting itself full after the deepest tilt: the tilt
    turns the bottle about the hand's approach axis (about the fingers' closing line the grasp lets it
    turn), every joint target respects the joint limits (pinocchio's IK alone reached joint 7 at -4.05
    rad, past its -2.90 limit, on 9 of these seeds), the joint steps keep the demos convertible, and the
    plan leaves time in the 350-step episode for the flow and the settling."""
    import actors.experts.pour as pour
    from actors.experts.motion import MAX_JOINT_STEP, ArmIK

    env, expert = pour_env, pour.PourExpert()
    base = env.unwrapped
    limits = base.agent.robot.get_qlimits()[:7]
    for seed in range(10):
        env.reset(seed=seed)
        ik = ArmIK(env, "panda_hand_tcp")
        closing = ik.link_pose().to_transformation_matrix()[:3, 1]
        hand_in_bottle = base.source_container.pose.inv() * ik.link_pose()
        direction = expert.pour_direction(base, ik, hand_in_bottle)
        assert abs(direction @ closing) > 0.99 and direction[2] == 0, (seed, direction, closing)
        bottle = expert.beside(base, direction)
        carry, _ = _plan_step(expert._move(ik, hand_in_bottle, expert.carry_path(base, bottle, direction)))
        deeper = expert.tilts(bottle, direction, expert.carry_tilt, expert.max_tilt, expert.tilt_step)
        tilt, deepest = _plan_step(expert._move(ik, hand_in_bottle, deeper))
        back, _ = _plan_step(expert._move(ik, hand_in_bottle,
                                          expert.tilts(bottle, direction, expert.max_tilt, 0.0,
                                                       expert.upright_step)))
        joints = np.array([*carry, *tilt, *back])[:, :7]
        assert ((joints >= limits[:, 0]) & (joints <= limits[:, 1])).all(), seed
        assert np.abs(np.diff(joints, axis=0)).max() <= MAX_JOINT_STEP + 1e-9, seed
        assert expert.grasp_steps + len(joints) < 290, (seed, len(joints))
        mouth = deepest.to_transformation_matrix()[:3, :3] @ [0, 0, pour.BOTTLE_MOUTH_HEIGHT] + deepest.p
        beaker = base.target_beaker.pose.p
        assert np.linalg.norm((mouth - beaker)[:2]) < pour.BEAKER_INNER_RADIUS, seed


@pytest.mark.slow
def test_the_pour_holds_its_tilt_while_the_liquid_flows_and_stops_ahead_of_the_count(pour_env,
                                                                                    monkeypatch):
    """Counts faked without physics: nothing flows for 5 tilt poses, then 20 particles a step arrive.
    The tilt must hold from then on (a tilt pours until the surface reaches the lip, so a deeper one would
    pour more than asked), and the tilt back must start once the count plus ``flow_lag`` steps of the
    current flow reaches the stop count, not when the count alone does."""
    import actors.experts.pour as pour
    from actors.experts.motion import ArmIK

    env, expert = pour_env, pour.PourExpert()
    env.reset(seed=0)
    base = env.unwrapped
    ik = ArmIK(env, "panda_hand_tcp")
    hand_in_bottle = base.source_container.pose.inv() * ik.link_pose()
    direction = expert.pour_direction(base, ik, hand_in_bottle)
    bottle = expert.beside(base, direction)
    _plan_step(expert._move(ik, hand_in_bottle, expert.carry_path(base, bottle, direction)))
    counts = iter([0] * 6 + [20 * i for i in range(1, 1000)])
    monkeypatch.setattr(pour, "_in_beaker", lambda _: next(counts))
    stop = 1000.0
    actions, last = _plan_step(expert.pour(base, ik, hand_in_bottle, bottle, direction, stop))
    arm = np.array(actions)[:, :7]
    moving = np.abs(np.diff(arm, axis=0)).max(axis=1) > 0
    flow_starts = int(np.flatnonzero(moving).max()) + 1
    assert 5 <= flow_starts <= 10 and not moving[flow_starts:].any()
    poured = 20 * (len(actions) - 5)
    assert stop - expert.flow_lag * 20 - 20 <= poured < stop, (poured, len(actions))
    assert isinstance(last, float)
    tilted_by = last - expert.carry_tilt
    assert 5 * expert.tilt_step - 1e-9 <= tilted_by <= 10 * expert.tilt_step + 1e-9, tilted_by


@pytest.mark.slow
def test_arm_ik_reports_a_solution_past_a_joint_limit(pour_env):
    """pinocchio's IK returns joint 7 past its limit without complaint; ``within_limits`` says so."""
    from actors.experts.motion import ArmIK

    pour_env.reset(seed=0)
    ik = ArmIK(pour_env, "panda_hand_tcp")
    assert ik.within_limits()
    ik.full_qpos[ik.arm_joints[6]] = -4.05
    assert not ik.within_limits()
