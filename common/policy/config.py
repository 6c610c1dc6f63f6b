"""Policy configuration: which backbone, and the GP2E options where the paper leaves a choice open.

The field names are the keys of the ``[policy]`` and ``[policy.gp2e]`` TOML tables.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass
class GP2EConfig:
    """Options of the guided self-attention backbone; see ``common.policy.gp2e`` for each reading."""

    fusion: Literal["p1_p2_p3", "p2_p3_p4"] = "p1_p2_p3"
    """The features fused into C of Eq. 2: "p1_p2_p3" concatenates P1, P2 and P3 (198 channels);
    "p2_p3_p4" is the text's "704 channels" reading."""
    key_dim: int = 32
    """d_k of Eq. 4: width of the learned query/key projections (summed over heads)."""
    value_dim: int = 48
    """Width of the value projection of C, i.e. of G (summed over heads)."""
    num_heads: int = 1
    """Attention heads; key_dim and value_dim are split evenly over them."""
    position_bias: Literal["fourier", "mlp", "none"] = "fourier"
    """B of Eq. 4: "fourier" folds a learned Fourier series of the points' offset into Q and K (no N x N
    tensor); "mlp" runs a tiny MLP on every pairwise offset (exact but N^2 work and memory per chunk); "none"
    drops B."""
    fourier_frequencies: int = 8
    """Frequencies per axis of the "fourier" position bias."""
    fourier_init_scale: float = 10.0
    """Initial frequency spread in radians per metre; 10 means wavelengths of roughly half a metre."""
    position_bias_init_std: float = 0.02
    """Std of the initial Fourier amplitudes: at 0.02 the bias starts with a logit spread of ~0.05 and,
    measured on the canary, stays there while the content logits grow to 3-5. Larger values (or a larger
    learning rate for the bias, position_bias_lr_scale) let it shape the logits: 0.3 with 10x the learning
    rate reached a spread of 0.8, but no higher canary success (docs/results.md)."""
    position_bias_lr_scale: float = 1.0
    """The position bias parameters learn at trainer.lr times this."""
    mlp_hidden: int = 16
    """Hidden width of the "mlp" position bias's pairwise MLP."""
    query_chunk: int = 256
    """Queries per chunk for the "mlp" bias, bounding its N x N working set to query_chunk x N."""

    def __post_init__(self) -> None:
        if not self.fourier_init_scale > 0:
            raise ValueError(f"fourier_init_scale must be > 0, got {self.fourier_init_scale}")
        if not self.position_bias_init_std >= 0 or not self.position_bias_lr_scale > 0:
            raise ValueError("position_bias_init_std must be >= 0 and position_bias_lr_scale > 0, got "
                             f"{self.position_bias_init_std}, {self.position_bias_lr_scale}")
        for name in ("key_dim", "value_dim", "num_heads", "fourier_frequencies", "mlp_hidden", "query_chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("key_dim", "value_dim"):
            width = getattr(self, name)
            if width % self.num_heads:
                raise ValueError(f"{name}={width} is not a multiple of num_heads={self.num_heads}")


@dataclass
class PolicyConfig:
    """The ``[policy]`` table: the network and what it sees; travels with every checkpoint."""

    backbone: Literal["pointnet", "gp2e"] = "pointnet"
    """Point-cloud encoder: "gp2e" (the paper's guided self-attention) or "pointnet" (the ManiSkill2-Learn
    baseline)."""
    head_hidden: list[int] = field(default_factory=lambda: [256, 256])
    """Hidden widths of the MLP head that maps the pooled features and the state to actions."""
    gp2e: GP2EConfig = field(default_factory=GP2EConfig)
    state_standardize: bool = True
    """Standardise the state with the training split's per-dimension mean and std (common.policy.state)."""
    qvel: Literal["keep", "drop", "dropout"] = "keep"
    """What the policy sees of qvel: "keep" (the baseline's input), "drop", or "dropout" (hidden per training
    sample with probability qvel_dropout). "drop" and "dropout" need schema-2 shards, which name the qvel
    dimensions; the run config's default is set in learner.config."""
    qvel_dropout: float = 0.5
    """With qvel = "dropout": the probability that a training sample's qvel is hidden."""
    action_chunk: int = 1
    """Actions predicted per observation (ACT's action chunking): the head predicts the demo's next
    action_chunk actions, and at evaluation each step's action is the temporal ensemble of every chunk that
    covers it, weighted exp(-chunk_ensemble_m * i) with i = 0 for the oldest. 1: one action per observation,
    the paper's and the baseline's policy."""
    chunk_ensemble_m: float = 0.01
    """Temporal ensemble weight decay m of action chunks: chunk i (0: the oldest) weighs exp(-m i)."""

    def __post_init__(self) -> None:
        if self.action_chunk < 1:
            raise ValueError(f"action_chunk must be at least 1, got {self.action_chunk}")
        if not self.chunk_ensemble_m >= 0:
            raise ValueError(f"chunk_ensemble_m must be >= 0, got {self.chunk_ensemble_m}")
        if not self.head_hidden or min(self.head_hidden) < 1:
            raise ValueError(f"head_hidden must list positive widths, got {self.head_hidden}")
        if not 0.0 <= self.qvel_dropout <= 1.0:
            raise ValueError(f"qvel_dropout must be in [0, 1], got {self.qvel_dropout}")
