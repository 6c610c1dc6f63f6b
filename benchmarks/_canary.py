"""Shared set-up for the service benchmarks: a PickCube-v0 policy spec and untrained weights."""

from __future__ import annotations

from common.checkpoint import state_dict_to_numpy
from common.contracts import PolicySpec
from common.policy import PolicyConfig, build_policy

PICKCUBE_STATE_DIM = 27
ACTION_BOUNDS = ([-1.0] * 8, [1.0] * 8)


def canary_policy(backbone: str = "gp2e") -> tuple[PolicySpec, dict]:
    """(policy spec for EvalWorker, numpy weights) of an untrained canary policy."""
    config = PolicyConfig(backbone=backbone)
    policy = build_policy(config, PICKCUBE_STATE_DIM, *ACTION_BOUNDS)
    spec = PolicySpec.of(config, PICKCUBE_STATE_DIM, *ACTION_BOUNDS)
    return spec, state_dict_to_numpy(policy.state_dict())
