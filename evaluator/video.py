"""Watch a policy: play a few evaluation episodes of a checkpoint and save each as an animated GIF.

Frames come from the simulator's render camera (``render_mode="rgb_array"``), not from the point
cloud the policy sees, so a person can tell what the robot did. GIFs are written with Pillow (no
video codec needed) and downscaled to keep them small enough to attach to a report.
"""

from __future__ import annotations

import io
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from PIL import Image

from common.atomic import write_atomically
from common.config import ConfigError, from_dict
from common.envs import EnvConfig
from common.rollout import play_episode


def env_config_for(checkpoint: Path, task: str, env_config: EnvConfig | dict[str, Any] | None) -> EnvConfig:
    """The env the checkpoint was trained on: given, else recorded in the checkpoint, else its run's
    config.json (older checkpoints), else the task's defaults."""
    if env_config is None:
        from common.checkpoint import load_checkpoint, trained_env

        env_config = trained_env(load_checkpoint(checkpoint), checkpoint)
    if env_config is None:
        config = EnvConfig(task=task)
    else:
        config = env_config if isinstance(env_config, EnvConfig) else from_dict(EnvConfig, dict(env_config))
    if config.task != task:
        raise ConfigError(f"{checkpoint} was trained on {config.task}, not {task}")
    return config


def record_episodes(checkpoint: str | Path, task: str, seeds: Iterable[int], out_dir: str | Path,
                    env_config: EnvConfig | dict[str, Any] | None = None, max_steps: int = 100,
                    fps: int = 10, frame_size: int = 256) -> list[Path]:
    """Play one episode per seed with the policy mean and write ``<task>-seed<seed>.gif`` for each.

    ``max_steps`` caps an episode (the env's own limit applies first); ``frame_size`` is the longer
    side of a frame in pixels. Returns the GIF paths in seed order.
    """
    import dataclasses

    from common.checkpoint import policy_from_checkpoint
    from common.envs import make_env

    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"no checkpoint at {checkpoint}")
    config = env_config_for(checkpoint, task, env_config)
    config = dataclasses.replace(config, env_kwargs={**config.env_kwargs, "render_mode": "rgb_array"})
    policy = policy_from_checkpoint(checkpoint)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(config)
    paths = []
    try:
        for seed in seeds:
            frames: list[Image.Image] = []

            def grab(_info=None, frames=frames) -> None:
                frames.append(render_frame(env, frame_size))

            play_episode(env, policy.episode_actor(), seed, max_steps, on_step=grab, on_reset=grab)
            path = out / f"{task}-seed{seed}.gif"
            animation = io.BytesIO()
            frames[0].save(animation, format="GIF", save_all=True, append_images=frames[1:],
                           duration=round(1000 / fps), loop=0, optimize=True)
            write_atomically(path, animation.getvalue())
            paths.append(path)
    finally:
        env.close()
    return paths


def render_frame(env, frame_size: int) -> Image.Image:
    """The render camera's current picture, downscaled to ``frame_size`` on its longer side."""
    picture = Image.fromarray(env.render())
    picture.thumbnail((frame_size, frame_size))
    return picture
