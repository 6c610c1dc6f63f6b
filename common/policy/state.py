"""The state vector's encoding inside the policy: standardisation and what the policy may see of qvel.

Raw, the state mixes joint angles up to ~2.4 rad with a goal position whose spread is a few cm, next to
a 512-d cloud feature: the goal, which the cameras never see on PickCube, drowns. Standardising every
dimension with the training split's mean and std puts each on the same footing. The statistics are
buffers, so they travel with the weights into checkpoints, env actors and ``evaluator.main``.

qvel under ``pd_joint_delta_pos`` is a copycat shortcut: the demo action is the PD controller's
tracking lag, which a linear map of qvel explains almost entirely, so a policy can fit the demos
without looking at the task. ``qvel = "drop"`` hides it (every qvel dimension reads as its training
mean), ``"dropout"`` hides it per training sample with probability ``qvel_dropout``, ``"keep"`` is the
baseline's input.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

# A dimension whose spread is below this (a constant, e.g. the base position in the world frame) is
# only centred: dividing by a near-zero std would turn float noise into huge inputs.
MIN_STD = 1e-4


class StateEncoder(nn.Module):
    """state (B, S) -> encoded state (B, S): standardised, with qvel hidden as configured."""

    def __init__(self, state_dim: int, standardize: bool, qvel: str, qvel_dropout: float) -> None:
        super().__init__()
        self.standardize = standardize
        self.qvel = qvel
        self.qvel_dropout = qvel_dropout
        self.register_buffer("mean", torch.zeros(state_dim))
        self.register_buffer("std", torch.ones(state_dim))
        self.register_buffer("qvel_mask", torch.zeros(state_dim))  # 1 on the qvel dimensions

    def fit(self, mean: Sequence[float] | np.ndarray, std: Sequence[float] | np.ndarray,
            qvel_dims: Sequence[int]) -> None:
        """Set the statistics (of the training split) and which dimensions are qvel."""
        mean_tensor = torch.as_tensor(np.asarray(mean, dtype=np.float32))
        std_tensor = torch.as_tensor(np.asarray(std, dtype=np.float32))
        if mean_tensor.shape != self.mean.shape or std_tensor.shape != self.std.shape:
            raise ValueError(f"statistics of shape {tuple(mean_tensor.shape)}, {tuple(std_tensor.shape)} "
                             f"for a state of {self.mean.numel()} dimensions")
        if not (torch.isfinite(mean_tensor).all() and torch.isfinite(std_tensor).all()):
            raise ValueError("state statistics must be finite")
        self.mean.copy_(mean_tensor)
        self.std.copy_(torch.where(std_tensor < MIN_STD, torch.ones_like(std_tensor), std_tensor))
        self.qvel_mask.zero_()
        if qvel_dims:
            self.qvel_mask[list(qvel_dims)] = 1.0

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        x = (state - self.mean) / self.std if self.standardize else state
        if self.qvel == "drop":
            x = x * (1.0 - self.qvel_mask)
        elif self.qvel == "dropout" and self.training and self.qvel_dropout > 0:
            hidden = torch.rand(x.shape[0], 1, device=x.device) < self.qvel_dropout
            x = x * (1.0 - hidden.to(x.dtype) * self.qvel_mask)
        return x
