"""The ManiSkill2-Learn PointNet baseline (Method I), as specified in the reference page, section 3.

Pointwise layers 6 -> 64 -> 128 -> 512 without bias, each followed by LayerNorm (eps 1e-6) over channels
and ReLU, the last one included, then a max over points. The layers are ``nn.Linear`` on channels-last
``(B, N, C)`` tensors: that is the same function as a kernel-1 ``Conv1d`` on ``(B, C, N)``, and it lets
LayerNorm normalise the channel axis without the two transposes per layer the Conv1d layout needs.
"""

from __future__ import annotations

from itertools import pairwise

import torch
import torch.nn.functional as F
from torch import nn

from common.policy.layer_norm_relu import LayerNormReLU, fused_layer_norm_relu_applies

POINT_CHANNELS = 6
LAYER_NORM_EPS = 1e-6


class PointwiseBlock(nn.Sequential):
    """Kernel-1 convolution without bias, LayerNorm over channels, ReLU; applied to each point alike.

    In bf16 on a CPU the LayerNorm and ReLU run as one native kernel (``layer_norm_relu``): it sums
    LayerNorm's weight and bias gradients in fp32, where PyTorch's sums them in bf16."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(
            nn.Linear(in_channels, out_channels, bias=False),
            nn.LayerNorm(out_channels, eps=LAYER_NORM_EPS),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        linear, norm, relu = self
        pre_norm = linear(x)
        if fused_layer_norm_relu_applies(pre_norm, norm.weight, norm.bias):
            return LayerNormReLU.apply(pre_norm, norm.weight, norm.bias, norm.eps)
        return relu(norm(pre_norm))


def point_features(xyz: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
    """P1: cat(xyz, rgb) on channels, (B, N, 6). rgb is already in [0, 1] (or -1 for goal points)."""
    with torch.no_grad():
        return torch.cat([xyz, rgb], dim=-1)


def max_over_points(x: torch.Tensor) -> torch.Tensor:
    """(B, N, C) -> (B, C). On CPU, pooling the (B, C, N) view is several times faster than ``amax`` or
    ``max(dim=1)`` (forward and backward); on CUDA its backward has no deterministic kernel, so ``amax``."""
    if x.is_cuda:
        return x.amax(dim=1)
    return F.adaptive_max_pool1d(x.transpose(1, 2), 1).squeeze(-1)


def max_and_index_over_points(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, C) -> the max over points and its point index, both (B, C); for a hand-written backward.
    The CPU path pools like ``max_over_points``, for the same speed."""
    if x.is_cuda:
        return x.max(dim=1)
    peak, index = F.adaptive_max_pool1d(x.transpose(1, 2), 1, return_indices=True)
    return peak.squeeze(-1), index.squeeze(-1)


class PointNet(nn.Module):
    """(xyz, rgb) of shape (B, N, 3) each -> global feature (B, 512)."""

    def __init__(self, channels: tuple[int, ...] = (POINT_CHANNELS, 64, 128, 512)) -> None:
        super().__init__()
        self.layers = nn.Sequential(*(PointwiseBlock(a, b) for a, b in pairwise(channels)))
        self.feature_dim = channels[-1]

    def forward(self, xyz: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
        return max_over_points(self.layers(point_features(xyz, rgb)))
