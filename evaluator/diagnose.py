"""``python -m evaluator.diagnose``: where a behaviour-cloned policy fails, beyond a success rate of 0.

A BC policy can fail because the data and the live env disagree (observation processing, frame,
state layout), because it has not fit the demos, or because small errors compound once it acts on its
own. Three measurements tell these apart, on one process and one simulator (no Ray):

1. parity: the processed observation after ``reset(seed)`` of a demo episode against the first
   stored transition of that episode (state vector difference; point clouds are random subsets, so
   only their bounding boxes are compared), then a replay of the stored actions: how far the live
   states drift from the stored ones, and whether the replay still succeeds;
2. open loop: the policy mean against the demo actions on the stored observations (MSE per action
   dimension, next to the variance of the actions, which is the MSE of predicting their mean);
3. closed loop: episodes on the demo seeds and on unseen seeds, with the task's own progress
   signals from ManiSkill2's ``info`` (minimum and final value of every numeric entry) and, for
   tasks with a rigid object (PickCube-v0), the fraction of steps the gripper holds it and the
   object's distance to the goal;
4. attention (GP2E only): on stored observations, how Eq. 4's softmax spreads over the points
   (entropy against a uniform spread, effective points, distance to the attended points), how much
   of the logits' spread comes from the content term and how much from the position bias, and the
   share of attention on goal points; the same numbers for a freshly initialised network show what
   training changed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from common.atomic import write_atomically
from common.cli import run_cli
from common.config import ConfigError
from common.envs.observation import GOAL_RGB
from common.rollout import play_episode

UNSEEN_SEED_BASE = 200_000
ATTENTION_OBSERVATIONS = 32


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m evaluator.diagnose", description=__doc__.split("\n\n")[0]
                                     .split(": ", 1)[1], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, metavar="CKPT", help="a run's checkpoint (.pt)")
    parser.add_argument("--shards", required=True, metavar="DIR", help="the shards the policy was trained on")
    parser.add_argument("--demos", required=True, metavar="TRAJECTORY.h5",
                        help="the demos the shards were converted from (for the episode seeds)")
    parser.add_argument("--episodes", type=int, default=3,
                        help="demo episodes, and as many unseen seeds, to run closed loop (default 3)")
    parser.add_argument("--max-episode-steps", type=int, default=200, help="closed-loop cap (default 200)")
    parser.add_argument("--json", dest="json_out", help="also write the measurements to this file")
    return parser.parse_args(argv)


def open_loop(policy, blocks) -> dict[str, Any]:
    """MSE of the policy mean against the demo actions, per action dimension; a chunking policy is judged on
    its chunk's first action, the one for the observation itself (the ensemble at rollout is closed loop)."""
    import torch

    predictions, actions = [], []
    for block in blocks:
        batch = {"xyz": torch.from_numpy(block.xyz.astype(np.float32)),
                 "rgb": torch.from_numpy(block.rgb.astype(np.float32)),
                 "state": torch.from_numpy(block.state.astype(np.float32))}
        predictions.append(policy.act(batch).numpy())
        actions.append(block.action)
    predicted, demo = np.concatenate(predictions), np.concatenate(actions)
    return {"transitions": int(demo.shape[0]), "mse": float(((predicted - demo) ** 2).mean()),
            "mse_per_dim": [round(float(x), 5) for x in ((predicted - demo) ** 2).mean(0)],
            "action_variance_per_dim": [round(float(x), 5) for x in demo.var(0)]}


def attention_spread(backbone, xyz, rgb) -> dict[str, float]:
    """Eq. 4's attention on a batch of observations: softmax entropy, logit spreads, attended distance."""
    import torch

    content, bias = backbone.attention_logits(xyz, rgb)
    weights = (content + bias).softmax(dim=-1)  # (B, H, N, N)
    entropy = -(weights * weights.clamp_min(1e-30).log()).sum(-1)
    distance = torch.cdist(xyz, xyz)[:, None]  # (B, 1, N, N)
    goal = (rgb == GOAL_RGB).all(-1).float()  # (B, N)
    spread = {"entropy_over_uniform": float(entropy.mean() / math.log(xyz.shape[1])),
              "effective_points": float(entropy.exp().mean()),
              "largest_weight": float(weights.amax(-1).mean()),
              "content_logit_std": float(content.std(-1).mean()),
              "bias_logit_std": float(bias.std(-1).mean()),
              "attended_distance_m": float((weights * distance).sum(-1).mean()),
              "mean_point_distance_m": float(distance.mean())}
    if goal.any():
        spread["goal_point_share"] = float(goal.mean())
        spread["goal_attention_share"] = float((weights * goal[:, None, None, :]).sum(-1).mean())
    return spread


def attention(payload, policy, blocks, observations: int) -> dict[str, Any] | None:
    """attention_spread of the checkpoint's GP2E and of the same network freshly initialised (seed 0)."""
    import torch

    from common.config import from_dict
    from common.policy import GP2E, PolicyConfig

    if not isinstance(policy.backbone, GP2E):
        return None
    xyz = np.concatenate([block.xyz for block in blocks]).astype(np.float32)
    rgb = np.concatenate([block.rgb for block in blocks]).astype(np.float32)
    chosen = np.linspace(0, len(xyz) - 1, min(observations, len(xyz))).round().astype(int)
    xyz_batch, rgb_batch = torch.from_numpy(xyz[chosen]), torch.from_numpy(rgb[chosen])
    torch.manual_seed(0)
    initial = GP2E(from_dict(PolicyConfig, payload["policy_config"]).gp2e).eval()
    return {"observations": len(chosen),
            "trained": attention_spread(policy.backbone, xyz_batch, rgb_batch),
            "initial": attention_spread(initial, xyz_batch, rgb_batch)}


def describe_attention(report: dict[str, Any]) -> str:
    lines = [f"attention on {report['observations']} demo observations (Eq. 4, mean over queries):"]
    for name in ("trained", "initial"):
        spread = report[name]
        line = (f"  {name}: entropy {spread['entropy_over_uniform']:.3f} of uniform, "
                f"{spread['effective_points']:.1f} effective points, largest weight "
                f"{spread['largest_weight']:.3f}; logit std content {spread['content_logit_std']:.3f}, "
                f"bias {spread['bias_logit_std']:.3f}; attended points {spread['attended_distance_m']:.3f} m "
                f"away (all points {spread['mean_point_distance_m']:.3f} m)")
        if "goal_attention_share" in spread:
            line += (f"; goal points get {spread['goal_attention_share']:.3f} of the attention "
                     f"({spread['goal_point_share']:.3f} of the points)")
        lines.append(line)
    return "\n".join(lines)


def parity(env, block, seed: int) -> dict[str, Any]:
    """The live env against the stored episode: at reset, and along a replay of the stored actions."""
    obs, _ = env.reset(seed=seed)
    stored = block.xyz[0].astype(np.float32)
    report = {"state_max_abs_diff": float(np.abs(obs["state"] - block.state[0]).max()),
              "xyz_bbox_max_abs_diff": float(max(np.abs(obs["xyz"].min(0) - stored.min(0)).max(),
                                                 np.abs(obs["xyz"].max(0) - stored.max(0)).max()))}
    drift, info = 0.0, {}
    for step, action in enumerate(block.action):
        if step > 0:
            drift = max(drift, float(np.abs(obs["state"] - block.state[step]).max()))
        obs, _, _, _, info = env.step(action)
    return report | {"replay_state_max_abs_diff": drift, "replay_success": bool(info.get("success", False))}


def closed_loop(env, policy, seed: int, max_steps: int) -> dict[str, Any]:
    """One deterministic episode with the task's progress signals tracked step by step."""
    raw = env.unwrapped
    holds_object = hasattr(raw, "obj") and hasattr(raw.agent, "check_grasp")
    has_goal = hasattr(raw, "obj") and hasattr(raw, "goal_pos")
    signals: dict[str, list[float]] = {}
    grasped = 0

    def track(info: dict[str, Any]) -> None:
        nonlocal grasped
        for key, value in info.items():
            if isinstance(value, (bool, int, float, np.number, np.bool_)):
                signals.setdefault(key, []).append(float(value))
        grasped += bool(holds_object and raw.agent.check_grasp(raw.obj))
        if has_goal:
            distance = float(np.linalg.norm(np.asarray(raw.goal_pos) - raw.obj.pose.p))
            signals.setdefault("obj_to_goal_m", []).append(distance)

    rollout = play_episode(env, policy.episode_actor(), seed, max_steps, on_step=track)
    steps = rollout.steps
    return {"seed": seed, "success": rollout.success, "steps": steps,
            "grasped_fraction": grasped / steps if holds_object else None,
            "signals": {key: {"min": min(values), "final": values[-1]} for key, values in signals.items()
                        if key not in ("success", "elapsed_steps")}}


def describe(episode: dict[str, Any]) -> str:
    parts = [f"seed {episode['seed']}: {'success' if episode['success'] else 'failure'} "
             f"in {episode['steps']} steps"]
    if episode["grasped_fraction"] is not None:
        parts.append(f"grasped {episode['grasped_fraction']:.0%} of steps")
    parts += [f"{key} min {value['min']:.3f} final {value['final']:.3f}"
              for key, value in episode["signals"].items()]
    return ", ".join(parts)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.episodes < 1 or args.max_episode_steps < 1:
        raise ConfigError("--episodes and --max-episode-steps must be at least 1")
    import torch

    from common.checkpoint import load_checkpoint, policy_from_payload, trained_env
    from common.config import from_dict
    from common.data.demos import open_demos
    from common.data.loader import PointSampler
    from common.data.shards import open_dataset
    from common.envs import EnvConfig, make_env

    torch.set_num_threads(1)
    if not Path(args.checkpoint).is_file():
        raise FileNotFoundError(f"checkpoint {args.checkpoint} does not exist")
    payload = load_checkpoint(args.checkpoint)
    trained = trained_env(payload, args.checkpoint)
    if trained is None:
        raise ConfigError(f"{args.checkpoint} does not record its env and sits in no run directory; it "
                          "predates env metadata in checkpoints")
    env_config = from_dict(EnvConfig, trained)
    dataset = open_dataset(args.shards)
    if dataset.meta.n_points < env_config.n_points or dataset.meta.obs_frame != env_config.obs_frame:
        raise ConfigError(f"{args.shards} holds {dataset.meta.n_points} points in the "
                          f"{dataset.meta.obs_frame} frame, the checkpoint expects {env_config.n_points} "
                          f"in {env_config.obs_frame}")
    # The clouds as the policy saw them in validation: the first n_points stored, goal points as trained.
    sampler = PointSampler.for_dataset(dataset.meta, env_config.n_points,
                                       keep_goal_points=env_config.effective_goal_points > 0)
    demos = open_demos(args.demos, expect_env_id=env_config.task)
    policy = policy_from_payload(payload)
    blocks = []
    for block in dataset.episodes():
        clouds = {"xyz": block.xyz, "rgb": block.rgb}
        sampler.validation(clouds)
        blocks.append(dataclasses.replace(block, **clouds))
        if len(blocks) == args.episodes:
            break
    demo_seeds = [demos[block.episode_id].reset_args()[0] for block in blocks]
    env = make_env(env_config)
    try:
        report = {"checkpoint": args.checkpoint, "task": env_config.task,
                  "parity": [parity(env, block, seed)
                             for block, seed in zip(blocks, demo_seeds, strict=True)],
                  "open_loop": open_loop(policy, blocks),
                  "attention": attention(payload, policy, blocks, ATTENTION_OBSERVATIONS),
                  "demo_seeds": [closed_loop(env, policy, seed, args.max_episode_steps)
                                 for seed in demo_seeds],
                  "unseen_seeds": [closed_loop(env, policy, UNSEEN_SEED_BASE + index, args.max_episode_steps)
                                   for index in range(args.episodes)]}
    finally:
        env.close()
        demos.close()
    worst = max(item["state_max_abs_diff"] for item in report["parity"])
    drift = max(item["replay_state_max_abs_diff"] for item in report["parity"])
    replayed = sum(item["replay_success"] for item in report["parity"])
    print(f"parity: state vectors differ by at most {worst:.2e} at reset between the live env and the "
          f"shards; replaying the stored actions, states drift by at most {drift:.2e} and "
          f"{replayed}/{len(report['parity'])} replays succeed")
    loop = report["open_loop"]
    print(f"open loop on {loop['transitions']} demo transitions: MSE {loop['mse']:.5f}\n"
          f"  per dimension {loop['mse_per_dim']}\n  action variance {loop['action_variance_per_dim']}")
    if report["attention"] is not None:
        print(describe_attention(report["attention"]))
    for name in ("demo_seeds", "unseen_seeds"):
        print(f"closed loop, {name.replace('_', ' ')}:")
        for episode in report[name]:
            print("  " + describe(episode))
    if args.json_out:
        write_atomically(args.json_out, json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
