"""Point-cloud BC policies: a backbone (PointNet or GP2E), late state concatenation, the tanh mean head.

A batch is a dict of tensors: "xyz" (B, N, 3) and "rgb" (B, N, 3) float32, rgb already in [0, 1] (goal
points carry -1), and "state" (B, S), raw as the env gives it: the policy's StateEncoder standardises it.
The policy returns the action mean (B, A), which is also the action at evaluation: the head is
deterministic. A policy with ``action_chunk`` k above 1 returns the means of the next k actions
(B, k, A); it acts through ``episode_actor``, which averages, at every step, all the chunks that cover
it (ACT's temporal ensembling).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping, Sequence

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
    def __init__(self, backbone: PointNet | GP2E, state_encoder: StateEncoder, head: TanhMeanHead,
                 chunk_ensemble_m: float) -> None:
        super().__init__()
        self.backbone = backbone
        self.state_encoder = state_encoder
        self.head = head
        self.chunk_ensemble_m = chunk_ensemble_m

    def forward(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        feature = self.backbone(batch["xyz"], batch["rgb"])
        state = self.state_encoder(batch["state"].float())
        return self.head(torch.cat([feature, state.to(feature.dtype)], dim=-1))

    @torch.no_grad()
    def act(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The mean of the observation's own action (B, A), without building a graph; for a chunking
        policy, the first of its chunk."""
        mean = self(batch)
        return mean[:, 0] if self.head.chunk > 1 else mean

    def act_on(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The action for one processed observation from an env (numpy in, numpy out), on its own."""
        return self.act(_one(observation))[0].cpu().numpy()

    def episode_actor(self) -> Callable[[Mapping[str, np.ndarray]], np.ndarray]:
        """What acts through one episode, from its first step: ``act_on``, or for a chunking policy a
        fresh temporal ensemble."""
        return self.act_on if self.head.chunk == 1 else TemporalEnsemble(self)


class TemporalEnsemble:
    """One episode of a chunking policy: every step predicts the next ``chunk`` actions, and the action
    taken is the mean of the predictions made for this step by the last ``chunk`` observations, weighted
    exp(-m * i) with i = 0 for the oldest (ACT's temporal ensembling, which smooths the switch between
    chunks and carries the motion through the demos' pauses)."""

    def __init__(self, policy: Policy):
        self.policy = policy
        self.chunks: deque[np.ndarray] = deque(maxlen=policy.head.chunk)

    def __call__(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        with torch.no_grad():
            self.chunks.append(self.policy(_one(observation))[0].float().cpu().numpy())
        newest = len(self.chunks) - 1
        # The chunk at position p (0: the oldest) was predicted newest - p steps ago: that entry is now.
        predictions = np.stack([chunk[newest - p] for p, chunk in enumerate(self.chunks)])
        weights = np.exp(-self.policy.chunk_ensemble_m * np.arange(len(predictions)))
        return (weights @ predictions / weights.sum()).astype(np.float32)


def _one(observation: Mapping[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {key: torch.from_numpy(value).unsqueeze(0) for key, value in observation.items()}


def build_policy(
    config: PolicyConfig,
    state_dim: int,
    action_low: Sequence[float] | np.ndarray,
    action_high: Sequence[float] | np.ndarray,
) -> Policy:
    """A policy with an identity state encoding; ``policy.state_encoder.fit`` sets its statistics."""
    backbone: PointNet | GP2E = PointNet() if config.backbone == "pointnet" else GP2E(config.gp2e)
    encoder = StateEncoder(state_dim, config.state_standardize, config.qvel, config.qvel_dropout)
    head = TanhMeanHead(backbone.feature_dim + state_dim, action_low, action_high, config.head_hidden,
                        config.action_chunk)
    return Policy(backbone, encoder, head, config.chunk_ensemble_m)
