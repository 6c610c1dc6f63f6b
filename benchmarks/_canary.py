"""Shared set-up for the service benchmarks: a PickCube-v0 policy spec and untrained weights."""

from __future__ import annotations

from actors.env_actor import state_dict_to_numpy
from common.config import to_dict
from common.policy import PolicyConfig, build_policy

PICKCUBE_STATE_DIM = 27
ACTION_BOUNDS = ([-1.0] * 8, [1.0] * 8)


def canary_policy(backbone: str = "gp2e") -> tuple[dict, dict]:
    """(policy spec for EvalWorker, numpy weights) of an untrained canary policy."""
    config = PolicyConfig(backbone=backbone)
    policy = build_policy(config, PICKCUBE_STATE_DIM, *ACTION_BOUNDS)
    spec = {"policy_config": to_dict(config), "state_dim": PICKCUBE_STATE_DIM,
            "action_low": ACTION_BOUNDS[0], "action_high": ACTION_BOUNDS[1]}
    return spec, state_dict_to_numpy(policy.state_dict())
