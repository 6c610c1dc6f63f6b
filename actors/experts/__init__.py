"""Scripted experts that generate demos in the official ManiSkill2 format (see ``docs/experts.md``)."""

from __future__ import annotations

import importlib

from common.config import ConfigError

_EXPERTS = {
    "PickCube-v0": "actors.experts.pick_cube:PickCubeExpert",
    "Fill-v0": "actors.experts.fill:FillExpert",
}
EXPERT_TASKS = tuple(_EXPERTS)


def make_expert(task: str):
    """The scripted expert for ``task``; ConfigError naming the tasks that have one."""
    if task not in _EXPERTS:
        raise ConfigError(f"no scripted expert for {task!r}; experts exist for {', '.join(EXPERT_TASKS)}")
    module, name = _EXPERTS[task].split(":")
    return getattr(importlib.import_module(module), name)()
