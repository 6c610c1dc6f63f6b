"""The batch-source contract the BC trainer consumes, and an in-memory implementation.

A training batch is a pure function of (source seed, step): a trainer resumed at step k draws exactly the
batches an uninterrupted run would have drawn, which is what makes resuming exact. Validation holds out
whole episodes, so the validation loss measures generalisation to unseen demonstrations rather than to
neighbouring frames of episodes the policy trained on.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from typing import Protocol, runtime_checkable

import numpy as np

BATCH_KEYS = ("xyz", "rgb", "state", "action")
_SPLIT_STREAM, _TRAIN_STREAM = 0, 1


@runtime_checkable
class BatchSource(Protocol):
    """Batches of float32 arrays: xyz (B, N, 3), rgb (B, N, 3), state (B, S), action (B, A), or
    (B, action_chunk, A) with a chunk of each sample's next demo actions."""

    state_dim: int
    action_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    qvel_dims: tuple[int, ...]  # state dimensions holding qvel; () where unknown
    gripper_dims: tuple[int, ...]  # action dimensions of the gripper; () where there is none or unknown
    action_chunk: int  # demo actions per sample

    def state_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension mean and std of the state over the training split."""
        ...

    def train_batch(self, batch_size: int, step: int) -> dict[str, np.ndarray]:
        """The training batch of ``step``; the same (source seed, step, batch_size) gives the same batch."""
        ...

    def validation_batches(self, batch_size: int) -> Iterator[dict[str, np.ndarray]]:
        """Every held-out sample once, in a fixed order; nothing if there is no validation split."""
        ...


class InMemoryBatchSource:
    """A BatchSource over arrays held in memory, split into train and validation by episode id.

    ``arrays`` maps each of BATCH_KEYS to an array whose first axis is the sample; ``episode_ids`` names
    the episode of each sample. ``round(val_fraction * episodes)`` episodes, drawn with ``seed``, are
    held out (at least one when val_fraction > 0, never all). Training samples are drawn uniformly with
    replacement, as a replay buffer would.
    """

    def __init__(
        self,
        arrays: Mapping[str, np.ndarray],
        episode_ids: Sequence[int] | np.ndarray,
        seed: int = 0,
        val_fraction: float = 0.1,
        action_low: Sequence[float] | np.ndarray | None = None,
        action_high: Sequence[float] | np.ndarray | None = None,
        qvel_dims: Sequence[int] = (),
        gripper_dims: Sequence[int] = (),
    ) -> None:
        missing = [key for key in BATCH_KEYS if key not in arrays]
        if missing:
            raise ValueError(f"arrays lack {', '.join(missing)}")
        episode_ids = np.asarray(episode_ids)
        lengths = {key: len(arrays[key]) for key in BATCH_KEYS}
        if len(set(lengths.values())) != 1 or len(episode_ids) != lengths["action"]:
            raise ValueError(f"arrays and episode_ids differ in length: {lengths}, {len(episode_ids)} ids")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        self.arrays = {key: arrays[key] for key in BATCH_KEYS}
        self.seed = seed
        self.state_dim = int(arrays["state"].shape[1])
        self.action_dim = int(arrays["action"].shape[1])
        unit = np.ones(self.action_dim, dtype=np.float32)
        self.action_low = -unit if action_low is None else np.asarray(action_low, dtype=np.float32)
        self.action_high = unit if action_high is None else np.asarray(action_high, dtype=np.float32)
        self.qvel_dims = tuple(qvel_dims)
        self.gripper_dims = tuple(gripper_dims)
        self.action_chunk = 1

        episodes = np.unique(episode_ids)
        n_val = round(val_fraction * len(episodes))
        if val_fraction > 0:
            n_val = min(max(n_val, 1), len(episodes) - 1)
        shuffled = np.random.default_rng([seed, _SPLIT_STREAM]).permutation(episodes)
        self.validation_episodes = np.sort(shuffled[:n_val])
        is_validation = np.isin(episode_ids, self.validation_episodes)
        self.train_indices = np.flatnonzero(~is_validation)
        self.validation_indices = np.flatnonzero(is_validation)
        if len(self.train_indices) == 0:
            raise ValueError("no training samples")

    def state_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        state = np.asarray(self.arrays["state"][self.train_indices], dtype=np.float64)
        return state.mean(axis=0), state.std(axis=0)

    def _gather(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        return {key: np.asarray(self.arrays[key][indices], dtype=np.float32) for key in BATCH_KEYS}

    def train_batch(self, batch_size: int, step: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.seed, _TRAIN_STREAM, step])
        return self._gather(self.train_indices[rng.integers(0, len(self.train_indices), batch_size)])

    def validation_batches(self, batch_size: int) -> Iterator[dict[str, np.ndarray]]:
        for start in range(0, len(self.validation_indices), batch_size):
            yield self._gather(self.validation_indices[start : start + batch_size])
