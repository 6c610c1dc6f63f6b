"""Behaviour cloning of the action mean (ManiSkill2-Learn's BC, as the GP2E paper trains it).

MSE between the policy's mean and the demo action, Adam with a constant learning rate of 3e-4, batch
256, no gradient clipping. Options beyond the baseline: ``gripper_loss_weight`` weighs the gripper's
action dimension in the training loss (the binary gripper holds most of the action variance, so it
dominates an unweighted MSE; the weights are normalised to a mean of 1, and the validation loss stays
the plain MSE so runs remain comparable), a cosine learning-rate decay, bf16 autocast, on by default
where the CPU has bf16 matrix units (AMX or AVX-512 BF16) or the GPU supports bf16, and an exponential
moving average of the weights (``ema_decay``).

With the average on, it is the policy the run deploys: validation, the evaluator's versions and a
checkpoint's ``model`` are the averaged weights, so ``evaluator.main`` and the env actors use it
unchanged; the weights being trained are kept beside them as ``training_model`` for resuming. Why: with
BC from a few hundred demos, success swings from one checkpoint to the next while the loss barely moves,
and an average of the recent weights is a smoother policy than any one of them.

At the start of a fresh run the policy's state encoder is fitted to the training split's state
statistics (``common.policy.state``).

Training runs in rounds of ``updates_per_round`` gradient steps (the paper's "500"); after every round
the loss on the held-out validation episodes is computed. ``set_stage`` switches to the paper's second
stage (smaller batch, fewer updates per round).

Reproducibility: the seed fixes the initial weights and the source fixes every batch as a function of
the step, so the same seed and data give the same weights on CPU, and a run resumed from a checkpoint
ends with the same weights as one that never stopped.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import logging
import math
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from common.checkpoint import (
    CHECKPOINT_FORMAT,
    capture_rng_states,
    load_checkpoint,
    restore_rng_states,
    save_checkpoint,
)
from common.config import from_dict, to_dict
from common.contracts import PolicySpec
from common.data.source import BatchSource
from common.policy import PolicyConfig, build_policy

logger = logging.getLogger(__name__)
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # glibc mallopt parameters (malloc.h)


@dataclass
class TrainerConfig:
    """The ``[trainer]`` table of a method preset."""

    lr: float = 3e-4
    """Adam learning rate (stage two keeps it)."""
    batch_size: int = 256
    """Training samples per gradient step in stage one (stage two: times controller.batch_scale); with
    data_parallel.workers, the global batch."""
    updates_per_round: int = 500
    """Gradient steps per training round (stage two: times controller.updates_scale); a round is the unit of
    eval.eval_every."""
    validation_batch_size: int = 256
    """Samples per batch of the validation loss computed after each round."""
    amp: Literal["auto", True, False] = "auto"
    """bfloat16 autocast (no loss scaling needed): "auto" turns it on where the hardware has bf16 matrix units
    (see bf16_is_fast), true or false force it."""
    gripper_loss_weight: float = 1.0
    """Weight of the gripper's action dimension in the training loss (1: plain MSE)."""
    lr_schedule: Literal["constant", "cosine"] = "constant"
    """How the learning rate moves: "constant", or "cosine" (it decays from lr to lr * lr_min_fraction over
    lr_decay_steps, then stays)."""
    lr_decay_steps: int = 10000
    """With lr_schedule = "cosine": gradient steps over which the learning rate decays."""
    lr_min_fraction: float = 0.05
    """With lr_schedule = "cosine": the learning rate it decays to, as a fraction of lr."""
    ema_decay: float = 0.0
    """Exponential moving average of the weights, deployed in their place (0: off). The decay ramps up as
    min(ema_decay, (1 + step) / (10 + step)), so the early average follows the fast-moving weights."""
    compile: bool = False
    """torch.compile the training forward; meant for GPUs, off by default."""
    deterministic: bool = True
    """torch.use_deterministic_algorithms (warn-only, so a GPU op without a deterministic kernel still
    runs)."""
    keep_host_memory: bool = True
    """On CPU, keep freed activation memory in the process for the next step (see keep_host_memory)."""

    def __post_init__(self) -> None:
        if not 0 < self.lr <= 1:
            raise ValueError(f"lr must be in (0, 1] (Adam's steps overflow far above that), got {self.lr}")
        if not self.gripper_loss_weight > 0 or not math.isfinite(self.gripper_loss_weight):
            raise ValueError(f"gripper_loss_weight must be positive, got {self.gripper_loss_weight}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0.0 <= self.lr_min_fraction <= 1.0:
            raise ValueError(f"lr_min_fraction must be in [0, 1], got {self.lr_min_fraction}")
        for name in ("batch_size", "updates_per_round", "validation_batch_size", "lr_decay_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")


@dataclass
class RoundStats:
    step: int
    stage: int
    batch_size: int
    updates: int
    train_loss: float
    validation_loss: float | None
    samples_per_second: float
    seconds: float


def keep_host_memory() -> bool:
    """Make glibc serve large tensors from its heap and never hand freed memory back to the OS.

    By default every tensor above 32 MB is a fresh mmap, so each CPU training step page-faults and
    zeroes all of its activations again; that costs about a third of a PointNet step at N = 1200. The
    price is that the process keeps its peak memory. Process-wide; False where the C library is not
    glibc.
    """
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (AttributeError, OSError):
        return False
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, -1))


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bf16 matmuls beat fp32 here: CPUs with AMX or AVX-512 BF16 (measured 5.5x on a 4096^2
    matmul on AMX), GPUs that support bf16."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class Trainer:
    def __init__(
        self,
        config: TrainerConfig,
        policy_config: PolicyConfig,
        source: BatchSource,
        device: str | torch.device = "cpu",
        seed: int = 0,
        fit_state: bool = True,
    ) -> None:
        self.config = config
        self.policy_config = policy_config
        self.source = source
        self.device = torch.device(device)
        self.seed = seed
        if config.deterministic:
            if self.device.type == "cuda":
                os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.use_deterministic_algorithms(True, warn_only=True)
            # Deterministic mode also fills every new tensor with NaN, a guard against kernels that read
            # memory they never wrote; ours write what they read, and the fill cost 3% of a CPU step.
            torch.utils.deterministic.fill_uninitialized_memory = False
        if config.keep_host_memory and self.device.type == "cpu" and not keep_host_memory():
            logger.info("keep_host_memory: not a glibc process; allocations stay as they are")
        if policy_config.qvel != "keep" and not source.qvel_dims:
            raise ValueError(f"policy.qvel = {policy_config.qvel!r} needs shards that say which state "
                             "dimensions are qvel (shard schema 2): reconvert the demos, or set "
                             "policy.qvel=keep")
        if source.action_chunk != policy_config.action_chunk:
            raise ValueError(f"policy.action_chunk = {policy_config.action_chunk} but the batches hold "
                             f"chunks of {source.action_chunk} actions")
        self.amp = bf16_is_fast(self.device) if config.amp == "auto" else bool(config.amp)
        seed_everything(seed)
        self.policy = build_policy(policy_config, source.state_dim, source.action_low, source.action_high)
        if fit_state:
            mean, std = source.state_statistics()
            self.policy.state_encoder.fit(mean, std, source.qvel_dims)
        self.policy.to(self.device)
        self.averaged = self._new_average() if config.ema_decay > 0 else None
        self.loss_weights = self._loss_weights(config.gripper_loss_weight, source)
        self.train_forward = torch.compile(self.policy) if config.compile else self.policy
        self.step = 0
        self.optimizer = self._new_optimizer()
        self.stage = 1
        self.batch_size = config.batch_size
        self.updates_per_round = config.updates_per_round
        self.metadata: dict[str, Any] = {}  # plain values saved with checkpoints (e.g. the env config)

    @property
    def precision(self) -> str:
        """What the matmuls train in: "bf16" under autocast, else "fp32"."""
        return "bf16" if self.amp else "fp32"

    def _new_average(self) -> torch.nn.Module:
        average = copy.deepcopy(self.policy)
        average.requires_grad_(False)
        return average

    @property
    def deployed_policy(self) -> torch.nn.Module:
        """The policy this run evaluates, validates and checkpoints as ``model``: the average when on."""
        return self.averaged if self.averaged is not None else self.policy

    @torch.no_grad()
    def _update_average(self) -> None:
        """One EMA step after the update of ``self.step`` (a function of the step, so resuming is exact)."""
        decay = min(self.config.ema_decay, (1 + self.step) / (10 + self.step))
        for average, current in zip(self.averaged.parameters(), self.policy.parameters(), strict=True):
            average.lerp_(current, 1.0 - decay)

    def _loss_weights(self, gripper_weight: float, source: BatchSource) -> torch.Tensor | None:
        """Per-action-dimension weights with mean 1, or None for the plain MSE."""
        if gripper_weight == 1.0:
            return None
        if not source.gripper_dims:
            raise ValueError("trainer.gripper_loss_weight needs shards that name the gripper's action "
                             "dimension (shard schema 2) on a task with a gripper: reconvert the demos, "
                             "or leave the weight at 1")
        weights = torch.ones(source.action_dim)
        weights[list(source.gripper_dims)] = gripper_weight
        return (weights / weights.mean()).to(self.device)

    def _new_optimizer(self) -> torch.optim.Adam:
        """Adam with one parameter group, or two when GP2E's position bias has its own lr scale."""
        scale = self.policy_config.gp2e.position_bias_lr_scale if self.policy_config.backbone == "gp2e" else 1
        base = self.learning_rate(self.step)
        if scale == 1:
            return torch.optim.Adam(self.policy.parameters(), lr=base)
        bias, rest = [], []
        for name, parameter in self.policy.named_parameters():
            (bias if name.startswith("backbone.position_bias.") else rest).append(parameter)
        return torch.optim.Adam([{"params": rest, "lr_scale": 1.0},
                                 {"params": bias, "lr_scale": scale, "lr": base * scale}], lr=base)

    def learning_rate(self, step: int) -> float:
        """The learning rate of ``step``: a function of the step alone, so resuming needs no state."""
        config = self.config
        if config.lr_schedule == "constant":
            return config.lr
        progress = min(step / config.lr_decay_steps, 1.0)
        floor = config.lr * config.lr_min_fraction
        return floor + (config.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def _autocast(self) -> contextlib.AbstractContextManager:
        if not self.amp:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)

    def to_device(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """A source batch as tensors on the training device."""
        return {
            key: torch.from_numpy(value).to(self.device, non_blocking=True) for key, value in batch.items()
        }

    def update(self, batch: dict[str, torch.Tensor], loss_scale: float = 1.0) -> torch.Tensor:
        """One gradient step of BC on ``batch``; returns the detached loss times ``loss_scale`` (no device
        sync). A data-parallel rank scales its part's loss so that the ranks' averaged gradient is the
        gradient of the whole batch's mean."""
        with self._autocast():
            mean = self.train_forward(batch)
        if self.loss_weights is None:
            loss = F.mse_loss(mean.float(), batch["action"])
        else:
            loss = (torch.square(mean.float() - batch["action"]) * self.loss_weights).mean()
        loss = loss * loss_scale
        if self.config.lr_schedule != "constant":
            for group in self.optimizer.param_groups:
                group["lr"] = self.learning_rate(self.step) * group.get("lr_scale", 1.0)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if self.averaged is not None:
            self._update_average()
        return loss.detach()

    def train_updates(self) -> float:
        """``updates_per_round`` gradient steps; returns their mean training loss."""
        self.policy.train()
        loss_sum = torch.zeros((), device=self.device)
        for _ in range(self.updates_per_round):
            batch, loss_scale = self.step_batch()
            loss_sum += self.update(self.to_device(batch), loss_scale)
            self.step += 1
        return self.round_loss(loss_sum)

    def step_batch(self) -> tuple[dict[str, np.ndarray], float]:
        """The batch this trainer trains on at the current step, and its loss scale."""
        return self.source.train_batch(self.batch_size, self.step), 1.0

    def round_loss(self, loss_sum: torch.Tensor) -> float:
        return loss_sum.item() / self.updates_per_round  # .item() waits for the device to finish

    def train_round(self) -> RoundStats:
        start = time.perf_counter()
        train_loss = self.train_updates()
        seconds = time.perf_counter() - start
        stats = RoundStats(
            step=self.step,
            stage=self.stage,
            batch_size=self.batch_size,
            updates=self.updates_per_round,
            train_loss=train_loss,
            validation_loss=self.validation_loss(),
            samples_per_second=self.updates_per_round * self.batch_size / seconds,
            seconds=seconds,
        )
        logger.debug("round %s", stats)
        return stats

    @torch.no_grad()
    def validation_loss(self) -> float | None:
        """Mean squared error of the deployed policy over every held-out sample; None without a
        validation split."""
        policy = self.deployed_policy
        policy.eval()
        squared_error, count = 0.0, 0
        for numpy_batch in self.source.validation_batches(self.config.validation_batch_size):
            batch = self.to_device(numpy_batch)
            with self._autocast():
                mean = policy(batch)
            squared_error += F.mse_loss(mean.float(), batch["action"], reduction="sum").item()
            count += batch["action"].numel()
        return squared_error / count if count else None

    def set_stage(self, stage: int, batch_size: int, updates_per_round: int, reset_optimizer: bool) -> None:
        """Switch training stage (the paper's stage two: batch x 0.8, updates per round x 0.9)."""
        if batch_size < 1 or updates_per_round < 1:
            raise ValueError(
                f"batch_size and updates_per_round must be >= 1, got {batch_size}, {updates_per_round}"
            )
        self.stage = stage
        self.batch_size = batch_size
        self.updates_per_round = updates_per_round
        if reset_optimizer:
            self.optimizer = self._new_optimizer()

    @property
    def policy_spec(self) -> PolicySpec:
        """What env actors need to rebuild this policy: its own config, which for a checkpoint from
        before the state encoder is the raw-state one it was trained with, not the run config's."""
        return PolicySpec.of(self.policy_config, self.source.state_dim, self.policy.head.action_low.tolist(),
                             self.policy.head.action_high.tolist())

    def checkpoint(self) -> dict[str, Any]:
        averaged = {} if self.averaged is None else {"training_model": self.policy.state_dict()}
        return {
            "format": CHECKPOINT_FORMAT,
            "model": self.deployed_policy.state_dict(),
            **averaged,
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "stage": self.stage,
            "batch_size": self.batch_size,
            "updates_per_round": self.updates_per_round,
            "seed": self.seed,
            "trainer_config": to_dict(self.config),
            **self.policy_spec.to_dict(),
            "rng": capture_rng_states(),
            "metadata": self.metadata,
        }

    def save(self, path: str | Path) -> Path:
        return save_checkpoint(self.checkpoint(), path)

    def load_weights(self, path: str | Path, optimizer: bool = True) -> None:
        """Take model (and optimizer) state from a checkpoint, keeping this run's step, stage and RNG:
        the stage switch reloads the best stage-one weights without rewinding the run."""
        self._restore_weights(load_checkpoint(path, map_location=self.device), optimizer)

    def _restore_weights(self, payload: dict[str, Any], optimizer: bool) -> None:
        """The trained weights, and the average from ``model`` where this trainer keeps one (a checkpoint
        saved without an average starts it at its weights)."""
        self.policy.load_state_dict(payload.get("training_model", payload["model"]))
        if self.averaged is not None:
            self.averaged.load_state_dict(payload["model"])
        if optimizer:
            self.optimizer.load_state_dict(payload["optimizer"])

    @classmethod
    def load(cls, path: str | Path, source: BatchSource, device: str | torch.device = "cpu") -> Trainer:
        """Resume a run exactly where ``save`` left it."""
        payload = load_checkpoint(path, map_location=device)
        if payload["state_dim"] != source.state_dim:
            raise ValueError(
                f"{path}: trained with state_dim {payload['state_dim']}, source has {source.state_dim}"
            )
        trainer = cls(
            from_dict(TrainerConfig, payload["trainer_config"]),
            from_dict(PolicyConfig, payload["policy_config"]),
            source,
            device,
            payload["seed"],
            fit_state=False,
        )
        trainer._restore_weights(payload, optimizer=True)
        trainer.step = payload["step"]
        trainer.stage = payload["stage"]
        trainer.batch_size = payload["batch_size"]
        trainer.updates_per_round = payload["updates_per_round"]
        trainer.metadata = payload.get("metadata", {})
        restore_rng_states(payload["rng"])
        return trainer
