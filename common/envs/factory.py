"""The one place that creates ManiSkill2 environments for the service.

``make_env`` validates the request (task id, device, level assets), prepares the simulator device
(``sim_device.activate``) and returns a :class:`ProcessedEnv` whose observations are already the
``xyz`` / ``rgb`` / ``state`` arrays the policies consume.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from common.envs import cpu_path, robot_meshes, sim_device
from common.envs.errors import EnvError
from common.envs.observation import ObservationProcessor, ObsFrame

SOFT_BODY_TASKS = ("Fill-v0", "Hang-v0", "Excavate-v0", "Pour-v0", "Pinch-v0", "Write-v0")
UNRENDERED_OBS_MODES = ("none", "state", "state_dict")  # ManiSkill2 takes no pictures in these
CANARY_TASK = "PickCube-v0"
TASKS = (*SOFT_BODY_TASKS, CANARY_TASK)
LEVEL_ASSET_TASKS = {"Pinch-v0": "pinch", "Write-v0": "write"}
# Tasks whose observation carries a goal_pos extra, the only ones env.goal_points applies to.
GOAL_POSITION_TASKS = (CANARY_TASK,)


@dataclass
class EnvConfig:
    """Everything that decides what an env produces; stored with demos, shards and checkpoints."""

    task: str = CANARY_TASK
    """ManiSkill2 task: one of the six soft-body tasks (Fill-v0, Hang-v0, Excavate-v0, Pour-v0, Pinch-v0,
    Write-v0) or the canary PickCube-v0."""
    control_mode: str = "pd_joint_delta_pos"
    """ManiSkill2 controller the policy's actions drive (the baseline's pd_joint_delta_pos: joint position
    deltas)."""
    obs_mode: str = "pointcloud"
    """ManiSkill2 observation mode; the policies read point clouds."""
    sim_device: str = "auto"
    """Where the simulator runs: "cuda" (ManiSkill2's own GPU path), "cpu" (this project's CPU path for the
    soft-body tasks) or "auto" (cuda when there is a GPU)."""
    n_points: int = 1200
    """Points per observation cloud, after downsampling (the paper's 1,200 by default; the quickstart 256)."""
    obs_frame: ObsFrame = "ee"
    """Frame of the clouds and positions the policy sees: "ee" (the end effector's, the baseline's), "base"
    (the robot base's) or "world"."""
    include_goal_image: bool = False
    """Append the task's goal image (Pinch-v0, Write-v0) to the state vector, scaled to [0, 1]."""
    goal_points: int = 0
    """Points marking the goal position, appended to the cloud with rgb -1 on tasks whose cameras do not see
    the goal (GOAL_POSITION_TASKS: PickCube-v0; ignored elsewhere)."""
    level_dir: str | None = None
    """Directory of Pinch-v0 and Write-v0 level files (unset: ManiSkill2's downloaded assets)."""
    render_shadows: bool = True
    """Soft-body tasks: render the shadow of their main light, as ManiSkill2 does. False makes a Fill-v0
    picture about 45 % cheaper but changes the colours in the clouds (not the physics): evaluate a policy
    the way it was trained."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments for gymnasium.make of the task, as a TOML table."""

    def __post_init__(self):
        check_task(self.task)
        if self.sim_device not in ("cuda", "cpu", "auto"):
            raise EnvError(f"sim_device must be 'cuda', 'cpu' or 'auto', got {self.sim_device!r}")
        if self.n_points < 1 or self.goal_points < 0:
            raise EnvError(f"n_points must be >= 1 and goal_points >= 0, got {self.n_points}, "
                           f"{self.goal_points}")


    @property
    def effective_goal_points(self) -> int:
        """The goal points this env's clouds really carry."""
        return self.goal_points if self.task in GOAL_POSITION_TASKS else 0


def check_task(task: str) -> None:
    if task not in TASKS:
        raise EnvError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")


def default_level_dir(task: str) -> Path:
    from mani_skill2 import ASSET_DIR

    return Path(ASSET_DIR) / LEVEL_ASSET_TASKS[task] / "levels"


def resolve_level_dir(task: str, level_dir: str | Path | None) -> Path | None:
    """Directory of Pinch/Write level files; a clear error with the download command if empty."""
    if task not in LEVEL_ASSET_TASKS:
        return None
    directory = Path(level_dir) if level_dir is not None else default_level_dir(task)
    if not any(directory.glob("*.h5")):
        name = LEVEL_ASSET_TASKS[task]
        raise EnvError(
            f"{task} needs its level assets and {directory} has none; download them with "
            f"`python -m mani_skill2.utils.download_asset {name}` (or pass level_dir=DIR)"
        )
    return directory.resolve()


def make_raw_env(config: EnvConfig, shared_vertex_robot: bool = True, **overrides: Any) -> gym.Env:
    """The ManiSkill2 env itself, on the requested simulator device, raw observations. On the CPU path a
    rigid task that renders draws its robot from shared-vertex meshes (``robot_meshes``: the same
    pictures but for a few pixels, rendered faster) unless ``shared_vertex_robot`` is False."""
    check_task(config.task)
    kwargs = dict(obs_mode=config.obs_mode, control_mode=config.control_mode, **config.env_kwargs)
    kwargs.update(overrides)
    level_dir = resolve_level_dir(config.task, config.level_dir)
    if level_dir is not None:
        kwargs["level_dir"] = str(level_dir)
    device = sim_device.resolve_sim_device(config.sim_device)
    if config.task in SOFT_BODY_TASKS:
        sim_device.activate(device)
        honour_shadow_setting()
        kwargs.setdefault("enable_shadow", config.render_shadows)
    elif device == "cpu":
        cpu_path.configure_rendering()
    cpu_path.check_vulkan()
    quiet_headless_renderer()
    import mani_skill2.envs  # noqa: F401  (registers the env ids)

    if not shared_vertex_robot or config.task in SOFT_BODY_TASKS or device != "cpu" or \
            kwargs["obs_mode"] in UNRENDERED_OBS_MODES:
        return gym.make(config.task, **kwargs)
    with robot_meshes.shared_vertex_robots():  # ManiSkill2 loads the robot inside its constructor
        env = gym.make(config.task, **kwargs)
    robot_meshes.use_for(env)
    return env


def fresh_scene(options: dict | None = None) -> dict:
    """Reset options that rebuild the scene (``ProcessedEnv.reset`` says why), over ``options``."""
    return {"reconfigure": True, **(options or {})}


def honour_shadow_setting() -> None:
    """Make ManiSkill2's soft-body envs cast shadows only when given ``enable_shadow`` (their own lighting
    casts one whatever it says)."""
    from mani_skill2.envs.mpm.base_env import MPMBaseEnv

    lighting = MPMBaseEnv._setup_lighting
    if getattr(lighting, "honours_enable_shadow", False):
        return

    def setup_lighting(env):
        lighting(env)
        if not env.enable_shadow:
            for light in env._scene.get_all_lights():
                light.shadow = False

    setup_lighting.honours_enable_shadow = True
    MPMBaseEnv._setup_lighting = setup_lighting


def quiet_headless_renderer() -> None:
    """Without a display SAPIEN's renderer logs "GLFW error: X11: The DISPLAY environment variable is
    missing" and "Continue without GLFW" for every env it makes: to a new user they read as failures, and
    they say nothing, since rendering is offscreen and ``check_vulkan`` has just shown that it works
    (with the renderer's full output, should it not). Headless, only its critical messages are kept."""
    if os.environ.get("DISPLAY"):
        return
    import sapien.core as sapien

    sapien.VulkanRenderer.set_log_level("critical")


class ProcessedEnv(gym.Wrapper):
    """A ManiSkill2 env whose observations are processed point clouds, reproducible per seed.

    The downsampling generator is re-seeded from the episode seed at every ``reset(seed=...)``, so
    the same seed gives the same observations whatever ran before.
    """

    def __init__(self, env: gym.Env, config: EnvConfig):
        super().__init__(env)
        self.config = config
        self.processor = ObservationProcessor(config.n_points, config.obs_frame, config.include_goal_image,
                                              config.goal_points)
        self._rng = np.random.default_rng(0)
        self.last_raw_obs: dict | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A seeded reset rebuilds the scene (ManiSkill2's ``reconfigure``), so that a seed means one
        episode whatever the env played before: after a plain reset PhysX keeps state from the last
        episode (PickCube-v0's expert episode for seed 6 differed from step 34 on, at the grasp, when
        seed 0 had run before it). It costs about 0.1 s on PickCube-v0 and 1 s on Fill-v0."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            options = fresh_scene(options)
        raw, info = self.env.reset(seed=seed, options=options)
        return self._process(raw), info

    def step(self, action):
        raw, reward, terminated, truncated, info = self.env.step(action)
        return self._process(raw), reward, terminated, truncated, info

    def observe(self) -> dict[str, np.ndarray]:
        """Render and process the current simulator state, e.g. after ``set_state`` during replay."""
        chain = []
        layer = self.env
        while isinstance(layer, gym.Wrapper):
            chain.append(layer)
            layer = layer.env
        raw = layer.get_obs()
        for wrapper in reversed(chain):
            if isinstance(wrapper, gym.ObservationWrapper):
                raw = wrapper.observation(raw)
        return self._process(raw)

    def state_layout(self) -> list[tuple[str, int]]:
        """(name, size) of each piece of the processed state, read off the last raw observation."""
        if self.last_raw_obs is None:
            raise RuntimeError("state_layout needs an observation: reset the env first")
        return self.processor.state_layout(self.last_raw_obs)

    def action_layout(self) -> list[tuple[str, int]]:
        """(name, size) of each controller's slice of the action, e.g. ("arm", 7), ("gripper", 1)."""
        controller = self.env.unwrapped.agent.controller
        parts = getattr(controller, "controllers", {"arm": controller})
        return [(name, int(np.prod(part.action_space.shape))) for name, part in parts.items()]

    def _process(self, raw: dict) -> dict[str, np.ndarray]:
        self.last_raw_obs = raw
        return self.processor(raw, self._rng)


def make_env(config: EnvConfig | None = None, **fields: Any) -> ProcessedEnv:
    """Create a processed env from an EnvConfig or its fields (``make_env(task="Fill-v0")``)."""
    if config is None:
        config = EnvConfig(**fields)
    elif fields:
        raise TypeError("pass either an EnvConfig or keyword fields, not both")
    return ProcessedEnv(make_raw_env(config), config)
