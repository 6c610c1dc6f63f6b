"""Point-cloud BC policies: a backbone (PointNet or GP2E), late state concatenation, the tanh mean head.

A batch is a dict of tensors: "xyz" (B, N, 3) and "rgb" (B, N, 3) float32, rgb already in [0, 1] (goal
points carry -1), and "state" (B, S). The policy returns the action mean (B, A), which is also the action
at evaluation: the head is deterministic.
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

__all__ = ["GP2E", "GP2EConfig", "Policy", "PointNet", "PolicyConfig", "TanhMeanHead", "build_policy"]


class Policy(nn.Module):
    def __init__(self, backbone: PointNet | GP2E, head: TanhMeanHead) -> None:
        super().__init__()
        self.backbone = backbone
        self.head = head

    def forward(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        feature = self.backbone(batch["xyz"], batch["rgb"])
        return self.head(torch.cat([feature, batch["state"].to(feature.dtype)], dim=-1))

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
    backbone: PointNet | GP2E = PointNet() if config.backbone == "pointnet" else GP2E(config.gp2e)
    head = TanhMeanHead(backbone.feature_dim + state_dim, action_low, action_high, config.head_hidden)
    return Policy(backbone, head)
