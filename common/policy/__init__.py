"""Point-cloud BC policies: a backbone (PointNet or GP2E), late state concatenation, the tanh mean head.

A batch is a dict of tensors: "xyz" (B, N, 3) and "rgb" (B, N, 3) float32, rgb already in [0, 1] (goal
points carry -1), and "state" (B, S), raw as the env gives it: the policy's StateEncoder standardises it.
The policy returns the action mean (B, A), which is also the action at evaluation: the head is
deterministic.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from common.policy.config import GP2EConfig, PolicyConfig
from common.policy.gp2e import GP2E
from common.policy.head import TanhMeanHead
from common.policy.pointnet import PointNet
from common.policy.state import StateEncoder

__all__ = ["GP2E", "GP2EConfig", "Policy", "PointNet", "PolicyConfig", "StateEncoder", "TanhMeanHead",
           "build_policy"]


class Policy(nn.Module):
    def __init__(self, backbone: PointNet | GP2E, state_encoder: StateEncoder, head: TanhMeanHead) -> None:
        super().__init__()
        self.backbone = backbone
        self.state_encoder = state_encoder
        self.head = head

    def forward(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        feature = self.backbone(batch["xyz"], batch["rgb"])
        state = self.state_encoder(batch["state"].float())
        return self.head(torch.cat([feature, state.to(feature.dtype)], dim=-1))

    @torch.no_grad()
    def act(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The evaluation action: the mean, without building a graph."""
        return self(batch)

    def act_on(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The evaluation action for one processed observation from an env (numpy in, numpy out)."""
        batch = {key: torch.from_numpy(value).unsqueeze(0) for key, value in observation.items()}
        return self.act(batch)[0].cpu().numpy()


def build_policy(
    config: PolicyConfig,
    state_dim: int,
    action_low: Sequence[float] | np.ndarray,
    action_high: Sequence[float] | np.ndarray,
) -> Policy:
    """A policy with an identity state encoding; ``policy.state_encoder.fit`` sets its statistics."""
    backbone: PointNet | GP2E = PointNet() if config.backbone == "pointnet" else GP2E(config.gp2e)
    encoder = StateEncoder(state_dim, config.state_standardize, config.qvel, config.qvel_dropout)
    head = TanhMeanHead(backbone.feature_dim + state_dim, action_low, action_high, config.head_hidden)
    return Policy(backbone, encoder, head)
