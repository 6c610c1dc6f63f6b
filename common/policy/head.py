"""The action head shared by both backbones (ManiSkill2-Learn's deterministic tanh head for BC).

MLP [F + S, 256, 256, A] with ReLU and no normalisation; the output layer starts near zero (default init
scaled by 0.01, bias 0) so the first actions sit at the middle of the action box. The mean is
tanh(out) mapped onto [low, high]; it is what both training and evaluation use, so the head is
deterministic and there is nothing to switch at evaluation time.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

OUTPUT_INIT_SCALE = 0.01


class TanhMeanHead(nn.Module):
    """features (B, in_dim) -> action mean (B, A) inside [action_low, action_high]; with ``chunk`` above
    1, the means of that many consecutive actions, (B, chunk, A)."""

    def __init__(
        self,
        in_dim: int,
        action_low: Sequence[float] | np.ndarray,
        action_high: Sequence[float] | np.ndarray,
        hidden: Sequence[int] = (256, 256),
        chunk: int = 1,
    ) -> None:
        super().__init__()
        low = torch.as_tensor(np.asarray(action_low, dtype=np.float32))
        high = torch.as_tensor(np.asarray(action_high, dtype=np.float32))
        if low.ndim != 1 or low.shape != high.shape or not bool((high > low).all()):
            raise ValueError(f"action bounds must be 1-d with high > low, got {low} and {high}")
        widths = [in_dim, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ReLU(inplace=True)]
        self.chunk = chunk
        output = nn.Linear(widths[-1], low.numel() * chunk)
        with torch.no_grad():
            output.weight.mul_(OUTPUT_INIT_SCALE)
            output.bias.zero_()
        self.mlp = nn.Sequential(*layers, output)
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)

    @property
    def action_dim(self) -> int:
        return self.action_low.numel()

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        squashed = torch.tanh(self.mlp(features))
        if self.chunk > 1:
            squashed = squashed.unflatten(-1, (self.chunk, self.action_dim))
        mean = squashed * (self.action_high - self.action_low) / 2 + (self.action_high + self.action_low) / 2
        # tanh saturates to exactly +-1, but the affine map can round one ulp past a bound.
        return torch.clamp(mean, self.action_low, self.action_high)
