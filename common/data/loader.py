"""ShardBatchSource: training batches streamed from shards with bounded memory and exact resume.

How batches are drawn (the trade-off). A batch must be a pure function of (seed, step) so that a resumed
run replays exactly, so there is no history-dependent shuffle buffer. Instead a fixed schedule decides
which shards are resident at each step:

- each epoch, the shards are put in an order drawn from ``(seed, epoch)`` and packed, in that order,
  into *windows* whose training transitions fit the memory budget;
- an epoch lasts ``steps_per_epoch = ceil(training transitions / schedule_batch_size)`` steps, split
  between its windows in proportion to their size (at least one step each);
- within a window the rows are permuted with ``(seed, epoch, window)`` and step ``i`` of the window takes
  rows ``i*B ... i*B+B-1`` of that permutation (wrapping), so at ``B = schedule_batch_size`` each
  training transition is drawn about once per epoch (window step counts are rounded).

Shuffling therefore mixes across all shards of a window, not across the whole dataset: a larger
``max_resident_transitions`` mixes better; when everything fits, the window is the whole training set
and nothing is ever reloaded. With ``prefetch`` a background thread loads (reads, verifies sha256,
decompresses) the next window while the current one is served, and a second one assembles the next
step's batch. Two windows must fit in the budget, so unless everything fits each window gets half of it,
with or without prefetch (prefetch changes speed, never the batches). Time the learner spends blocked
on loading or assembling is accumulated in ``wait_seconds``.

Points. Shards may store more points per cloud than the policy sees (``points``): every training sample
then gets a fresh random subset of its stored cloud at every step (and of its goal cloud, if any), drawn
from ``(seed, step)`` like the rest of the batch, plus optional Gaussian xyz jitter of ``xyz_jitter`` m on
the scene points. Goal-marker points are kept as they are, or dropped when ``goal_points`` is off.
Validation takes the first ``points`` of each stored cloud (already a random subset), never jittered;
with ``resample_points`` off, so does training: each transition then has one fixed subset, as shards
stored at ``points`` would give (the ablation of per-batch resampling).

Action chunks. With ``action_chunk`` k above 1 every sample's ``action`` holds its own demo action and
the next k - 1 of its episode (shards never split an episode), for a policy that predicts a chunk.

The train/validation split is by episode: ``round(val_fraction * episodes)`` episodes (at least one
when val_fraction > 0, never all) with the smallest hash of (split_seed, source, episode id) are held
out, so the split does not move when the learner's seed changes.
"""

from __future__ import annotations

import bisect
import hashlib
import math
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.data.shards import Dataset, DatasetMeta, EpisodeBlock, ShardError, check_compatible, open_dataset

_SHARD_ORDER_STREAM, _ROW_ORDER_STREAM, _POINT_STREAM = 0, 1, 2
_BATCH_KEYS = ("xyz", "rgb", "state", "action")
_ID_KEYS = ("episode_id", "step_index", "dataset_index")
_CACHED_EPOCHS = 4


@dataclass(frozen=True)
class LoaderConfig:
    """Knobs of ShardBatchSource; the defaults suit one task's demos on a machine with a few GB free."""

    val_fraction: float = 0.1
    split_seed: int = 0
    max_resident_transitions: int = 65536  # ~1 GB at 1200 points stored as float16
    schedule_batch_size: int = 256
    prefetch: bool = True
    # Threads decoding the shards of a window in parallel (zstd, sha256 and numpy copies release the GIL):
    # a trainer consuming B * steps/s transitions needs about that many decoded per second when streaming.
    load_threads: int = 4
    # Points per cloud handed to the policy; None: as stored. At most the stored count.
    points: int | None = None
    # Keep the goal-marker points the shards carry (PickCube-v0 converted with --goal-points).
    goal_points: bool = True
    xyz_jitter: float = 0.0  # m, std of Gaussian noise on the training clouds' scene points
    # Draw a fresh subset of the stored points for every training sample; off: always the first ``points``.
    resample_points: bool = True
    # Demo actions per sample (the policy's action_chunk): above 1, ``action`` is (B, action_chunk, A),
    # the transition's action and the next ones of its episode, the episode's last repeated past its end.
    action_chunk: int = 1

    def __post_init__(self) -> None:
        if self.action_chunk < 1:
            raise ValueError(f"action_chunk must be at least 1, got {self.action_chunk}")
        if self.points is not None and self.points < 1:
            raise ValueError(f"points must be at least 1, got {self.points}")
        if not 0.0 <= self.xyz_jitter < 0.1:
            raise ValueError(f"xyz_jitter must be in [0, 0.1) m, got {self.xyz_jitter}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.max_resident_transitions <= 0:
            raise ValueError(
                f"max_resident_transitions must be positive, got {self.max_resident_transitions}"
            )
        for name in ("schedule_batch_size", "load_threads"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class _ShardRef:
    dataset_index: int
    shard_index: int
    n_train: int
    n_validation: int


@dataclass(frozen=True)
class _ResidentShard:
    """The training rows of one shard, in stored dtypes (float16 clouds are cast per batch)."""

    arrays: dict[str, np.ndarray]
    episode_id: np.ndarray
    step_index: np.ndarray
    dataset_index: int


@dataclass(frozen=True)
class _Window:
    shard_ids: tuple[int, ...]
    first_step: int  # relative to the epoch's start
    n_steps: int


@dataclass(frozen=True)
class _ActiveWindow:
    """Everything a batch of this window needs; immutable, so the batch thread may hold it safely."""

    key: tuple[int, int]
    shard_ids: tuple[int, ...]
    shards: tuple[_ResidentShard, ...]
    offsets: np.ndarray
    row_order: np.ndarray
    first_step: int  # absolute step
    n_steps: int


def split_episodes(
    keys: Sequence[tuple[str, int]], val_fraction: float, split_seed: int
) -> tuple[set[tuple[str, int]], set[tuple[str, int]]]:
    """(train, validation) sets of (source, episode_id), stable under the learner's seed."""

    def rank(key: tuple[str, int]) -> bytes:
        return hashlib.blake2b(f"{split_seed}\0{key[0]}\0{key[1]}".encode(), digest_size=8).digest()

    ordered = sorted(set(keys), key=lambda key: (rank(key), key))
    n_val = round(val_fraction * len(ordered))
    if val_fraction > 0:
        n_val = min(max(n_val, 1), len(ordered) - 1)
    return set(ordered[n_val:]), set(ordered[:n_val])


@dataclass(frozen=True)
class PointSampler:
    """Cuts a stored cloud (scene [, goal cloud] [, goal points]) down to what the policy sees."""

    stored: int  # points per stored cloud part
    points: int  # points per part handed to the policy
    cloud_parts: int  # 1, or 2 with a goal cloud
    goal_points: int  # goal-marker points at the end of the stored cloud
    keep_goal_points: bool
    xyz_jitter: float
    seed: int
    resample: bool = True

    @classmethod
    def for_dataset(cls, meta: DatasetMeta, points: int | None, keep_goal_points: bool,
                    xyz_jitter: float = 0.0, seed: int = 0, resample: bool = True) -> PointSampler:
        """The sampler that hands ``points`` per cloud part of ``meta``'s shards to a policy."""
        points = meta.n_points if points is None else points
        if points > meta.n_points:
            raise ValueError(f"the shards store {meta.n_points} points per cloud, fewer than the {points} "
                             f"asked for; convert with --n-points {points} or more")
        return cls(stored=meta.n_points, points=points, cloud_parts=2 if meta.goal_cloud else 1,
                   goal_points=meta.goal_points, keep_goal_points=keep_goal_points, xyz_jitter=xyz_jitter,
                   seed=seed, resample=resample)

    @property
    def cuts_nothing(self) -> bool:
        """Every stored point reaches the policy (no subset drawn, no goal points dropped)."""
        return self.points == self.stored and (self.keep_goal_points or not self.goal_points)

    @property
    def points_per_obs(self) -> int:
        return self.points * self.cloud_parts + (self.goal_points if self.keep_goal_points else 0)

    def _cut(self, xyz: np.ndarray, rgb: np.ndarray, index: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray]:
        """Keep ``index`` (B, points) of each cloud part, or its first ``points`` when None."""
        xyz_parts, rgb_parts = [], []
        for part in range(self.cloud_parts):
            start = part * self.stored
            if index is None:
                xyz_parts.append(xyz[:, start:start + self.points])
                rgb_parts.append(rgb[:, start:start + self.points])
            else:
                chosen = (index + start)[..., None]
                xyz_parts.append(np.take_along_axis(xyz, chosen, axis=1))
                rgb_parts.append(np.take_along_axis(rgb, chosen, axis=1))
        if self.goal_points and self.keep_goal_points:
            xyz_parts.append(xyz[:, -self.goal_points:])
            rgb_parts.append(rgb[:, -self.goal_points:])
        return np.concatenate(xyz_parts, axis=1), np.concatenate(rgb_parts, axis=1)

    def train(self, batch: dict[str, np.ndarray], step: int) -> None:
        """Resample and jitter the batch's clouds in place of its xyz and rgb (a function of seed, step)."""
        if self.cuts_nothing and not self.xyz_jitter:
            return
        rng = np.random.default_rng([self.seed, _POINT_STREAM, step])
        size = batch["xyz"].shape[0]
        index = None
        if self.points < self.stored and self.resample:
            index = np.argpartition(rng.random((size, self.stored)), self.points - 1, axis=1)[:, :self.points]
        xyz, rgb = self._cut(batch["xyz"], batch["rgb"], index)
        if self.xyz_jitter:
            xyz = np.ascontiguousarray(xyz)
            noise = rng.normal(0.0, self.xyz_jitter, (size, self.points, 3))
            xyz[:, :self.points] += noise.astype(np.float32)
        batch["xyz"], batch["rgb"] = np.ascontiguousarray(xyz), np.ascontiguousarray(rgb)

    def validation(self, batch: dict[str, np.ndarray]) -> None:
        if self.cuts_nothing:
            return
        xyz, rgb = self._cut(batch["xyz"], batch["rgb"], None)
        batch["xyz"], batch["rgb"] = np.ascontiguousarray(xyz), np.ascontiguousarray(rgb)


class _Schedule:
    """Which window is resident at each step; depends only on the shard sizes, seed and budget."""

    def __init__(self, train_counts: Sequence[int], seed: int, window_cap: int, steps_per_epoch: int):
        self.train_counts = train_counts
        self.eligible = np.array([i for i, n in enumerate(train_counts) if n > 0])
        self.seed = seed
        self.window_cap = window_cap
        self.steps_per_epoch = steps_per_epoch
        self._epochs: dict[int, tuple[list[_Window], list[int]]] = {}

    def windows(self, epoch: int) -> list[_Window]:
        return self._epoch(epoch)[0]

    def locate(self, step: int) -> tuple[int, int]:
        """(epoch, window index) of a step."""
        epoch, offset = divmod(step, self.steps_per_epoch)
        starts = self._epoch(epoch)[1]
        return epoch, bisect.bisect_right(starts, offset) - 1

    def following(self, epoch: int, index: int) -> tuple[int, int]:
        return (epoch, index + 1) if index + 1 < len(self.windows(epoch)) else (epoch + 1, 0)

    def _epoch(self, epoch: int) -> tuple[list[_Window], list[int]]:
        if epoch not in self._epochs:
            if len(self._epochs) >= _CACHED_EPOCHS:
                self._epochs.pop(next(iter(self._epochs)))
            self._epochs[epoch] = self._pack(epoch)
        return self._epochs[epoch]

    def _pack(self, epoch: int) -> tuple[list[_Window], list[int]]:
        order = np.random.default_rng([self.seed, _SHARD_ORDER_STREAM, epoch]).permutation(self.eligible)
        groups: list[list[int]] = [[]]
        filled = 0
        for shard_id in order.tolist():
            count = self.train_counts[shard_id]
            if groups[-1] and filled + count > self.window_cap:
                groups.append([])
                filled = 0
            groups[-1].append(shard_id)
            filled += count
        sizes = [sum(self.train_counts[i] for i in group) for group in groups]
        total, spare = sum(sizes), self.steps_per_epoch - len(groups)
        cumulative = np.concatenate([[0], np.cumsum(sizes)])
        bounds = [k + (spare * int(cumulative[k])) // total for k in range(len(groups) + 1)]
        windows = [
            _Window(tuple(group), bounds[k], bounds[k + 1] - bounds[k]) for k, group in enumerate(groups)
        ]
        return windows, bounds[:-1]


class ShardBatchSource:
    """A BatchSource over one or more converted datasets (see the module docstring for the schedule)."""

    def __init__(
        self,
        paths: str | Path | Sequence[str | Path],
        seed: int = 0,
        config: LoaderConfig | None = None,
    ):
        self.config = config or LoaderConfig()
        self.seed = seed
        path_list = [paths] if isinstance(paths, str | Path) else list(paths)
        if not path_list:
            raise ValueError("no dataset folders given")
        self.datasets: list[Dataset] = [open_dataset(p) for p in path_list]
        check_compatible(self.datasets)
        meta = self.datasets[0].meta
        self.state_dim = meta.state_dim
        self.action_dim = meta.action_dim
        self.action_low = np.asarray(meta.action_low, dtype=np.float32)
        self.action_high = np.asarray(meta.action_high, dtype=np.float32)
        self.action_chunk = self.config.action_chunk
        try:
            self.point_sampler = PointSampler.for_dataset(meta, self.config.points, self.config.goal_points,
                                                          self.config.xyz_jitter, seed,
                                                          self.config.resample_points)
        except ValueError as exc:
            raise ValueError(f"{path_list[0]}: {exc}") from None
        self.points_per_obs = self.point_sampler.points_per_obs
        self.qvel_dims = meta.dims_of("state", "qvel")
        self.gripper_dims = meta.dims_of("action", "gripper")

        keys = [(d.meta.source, e) for d in self.datasets for e in d.episode_lengths]
        train, validation = split_episodes(keys, self.config.val_fraction, self.config.split_seed)
        self._validation_keys = validation
        self.train_episodes = sorted(
            (d.meta.source, e)
            for d in self.datasets
            for e in d.episode_lengths
            if (d.meta.source, e) in train
        )
        self.validation_episodes = sorted(validation)
        self._shards = [
            _ShardRef(
                dataset_index,
                shard_index,
                n_train=sum(n for e, n in shard.episodes if (dataset.meta.source, e) in train),
                n_validation=sum(n for e, n in shard.episodes if (dataset.meta.source, e) in validation),
            )
            for dataset_index, dataset in enumerate(self.datasets)
            for shard_index, shard in enumerate(dataset.shards)
        ]
        self.n_train_transitions = sum(s.n_train for s in self._shards)
        self.n_validation_transitions = sum(s.n_validation for s in self._shards)
        if self.n_train_transitions == 0:
            raise ShardError(f"{path_list[0]}: no training transitions (dataset empty or all held out)")
        self._schedule = self._build_schedule()
        self.steps_per_epoch = self._schedule.steps_per_epoch

        self.wait_seconds = 0.0
        self.shards_loaded = 0
        self.peak_resident_transitions = 0
        self._resident: dict[int, _ResidentShard] = {}
        self._reserved = 0
        self._active: _ActiveWindow | None = None
        self._next_key: tuple[int, int] | None = None
        self._next_future: Future[_ActiveWindow] | None = None
        self._batch_key: tuple[int, int] | None = None
        self._batch_future: Future[dict[str, np.ndarray]] | None = None
        self._window_pool = ThreadPoolExecutor(1, "shard-prefetch") if self.config.prefetch else None
        self._batch_pool = ThreadPoolExecutor(1, "batch-prefetch") if self.config.prefetch else None
        self._read_pool = ThreadPoolExecutor(self.config.load_threads, "shard-read")

    def _build_schedule(self) -> _Schedule:
        budget = self.config.max_resident_transitions
        counts = [s.n_train for s in self._shards]
        # Two windows share the budget (the one served, the one prefetched) whether or not prefetch is on,
        # so that turning it off changes speed, never the batches.
        cap = self.n_train_transitions if self.n_train_transitions <= budget else budget // 2
        largest = max(range(len(counts)), key=counts.__getitem__)
        if counts[largest] > cap:
            ref = self._shards[largest]
            dataset = self.datasets[ref.dataset_index]
            shard_path = dataset.root / dataset.shards[ref.shard_index].file
            raise ValueError(
                f"max_resident_transitions={budget} is too small: {shard_path} holds {counts[largest]} "
                f"training transitions and two windows must fit; raise it to at least {2 * counts[largest]} "
                "or write smaller shards"
            )
        eligible = sum(1 for n in counts if n > 0)
        steps = max(math.ceil(self.n_train_transitions / self.config.schedule_batch_size), eligible)
        return _Schedule(counts, self.seed, cap, steps)

    @property
    def resident_transitions(self) -> int:
        """Training transitions held in memory now, counting a window still being prefetched."""
        return sum(self._shards[i].n_train for i in self._resident) + self._reserved

    def train_batch(self, batch_size: int, step: int, include_ids: bool = False) -> dict[str, np.ndarray]:
        """The batch of ``step``: a pure function of (seed, step, batch_size) whatever came before.

        ``include_ids`` adds ``episode_id``, ``step_index`` and ``dataset_index`` (B,) int64, to
        inspect what a batch holds.
        """
        if batch_size <= 0 or step < 0:
            raise ValueError(f"batch_size must be positive and step non-negative, got {batch_size}, {step}")
        started = time.perf_counter()
        window = self._window_for(step)
        if self._batch_future is not None and self._batch_key == (batch_size, step):
            batch = self._batch_future.result()
        else:
            batch = _assemble(window, batch_size, step, self.point_sampler)
        self.wait_seconds += time.perf_counter() - started
        self._batch_key, self._batch_future = None, None
        self._prefetch_after(batch_size, step)
        if not include_ids:
            batch = {key: batch[key] for key in _BATCH_KEYS}
        return batch

    def validation_batches(
        self, batch_size: int, include_ids: bool = False
    ) -> Iterator[dict[str, np.ndarray]]:
        """Every held-out transition once, in shard order, reading one shard at a time."""
        carry: list[dict[str, np.ndarray]] = []
        carried = 0
        for ref in self._shards:
            if ref.n_validation == 0:
                continue
            dataset = self.datasets[ref.dataset_index]
            blocks = [
                b
                for b in dataset.read_shard(dataset.shards[ref.shard_index])
                if (dataset.meta.source, b.episode_id) in self._validation_keys
            ]
            for block in blocks:
                episode_id = np.full(block.n_transitions, block.episode_id, dtype=np.int64)
                carry.append(
                    {
                        "xyz": block.xyz,
                        "rgb": block.rgb,
                        "state": block.state,
                        "action": chunk_actions(block.action, episode_id, self.config.action_chunk),
                        "episode_id": episode_id,
                        "step_index": block.step.astype(np.int64),
                        "dataset_index": np.full(block.n_transitions, ref.dataset_index, dtype=np.int64),
                    }
                )
                carried += block.n_transitions
                while carried >= batch_size:
                    joined = {k: np.concatenate([c[k] for c in carry]) for k in carry[0]}
                    yield self._validation_batch(joined, batch_size, include_ids)
                    rest = {k: v[batch_size:] for k, v in joined.items()}
                    carried -= batch_size
                    carry = [rest] if carried else []
        if carried:
            joined = {k: np.concatenate([c[k] for c in carry]) for k in carry[0]}
            yield self._validation_batch(joined, carried, include_ids)

    def _validation_batch(self, joined: dict[str, np.ndarray], size: int, include_ids: bool
                          ) -> dict[str, np.ndarray]:
        batch = _as_batch(joined, size, include_ids)
        self.point_sampler.validation(batch)
        return batch

    def state_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension mean and std of the state over every training transition (float64 sums)."""
        total = np.zeros(self.state_dim)
        squares = np.zeros(self.state_dim)
        count = 0
        for ref in self._shards:
            if ref.n_train == 0:
                continue
            for block in self._train_blocks(ref):
                state = block.state.astype(np.float64)
                total += state.sum(axis=0)
                squares += np.square(state).sum(axis=0)
                count += len(state)
        mean = total / count
        return mean, np.sqrt(np.maximum(squares / count - np.square(mean), 0.0))

    def close(self) -> None:
        """Stop the prefetch threads (waits for a load in progress)."""
        for pool in (self._window_pool, self._batch_pool, self._read_pool):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> ShardBatchSource:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _window_for(self, step: int) -> _ActiveWindow:
        key = self._schedule.locate(step)
        if self._active is not None and self._active.key == key:
            return self._active
        if self._next_future is not None and self._next_key == key:
            window = self._next_future.result()
        else:
            if self._next_future is not None:
                wait([self._next_future])  # a jump (resume, skipped steps): the stray load is discarded
            spec = self._schedule.windows(key[0])[key[1]]
            self._resident = {i: self._resident[i] for i in spec.shard_ids if i in self._resident}
            self._active, self._reserved = None, 0
            self._reserve([i for i in spec.shard_ids if i not in self._resident])
            window = self._build_window(key, spec, dict(self._resident))
        self._next_future, self._next_key = None, None
        self._active = window
        self._resident = dict(zip(window.shard_ids, window.shards, strict=True))
        self._reserved = 0
        self._start_window_prefetch()
        return window

    def _start_window_prefetch(self) -> None:
        if self._window_pool is None or self._active is None:
            return
        key = self._schedule.following(*self._active.key)
        spec = self._schedule.windows(key[0])[key[1]]
        shared = {i: self._resident[i] for i in spec.shard_ids if i in self._resident}
        self._reserve([i for i in spec.shard_ids if i not in shared])
        self._next_key = key
        self._next_future = self._window_pool.submit(self._build_window, key, spec, shared)

    def _prefetch_after(self, batch_size: int, step: int) -> None:
        """Start assembling the next step's batch, also across a window boundary once that window is in."""
        window = self._active
        if self._batch_pool is None or window is None:
            return
        if step + 1 < window.first_step + window.n_steps:
            source: _ActiveWindow | Future[_ActiveWindow] = window
        elif self._next_future is not None and self._schedule.locate(step + 1) == self._next_key:
            source = self._next_future
        else:
            return
        self._batch_key = (batch_size, step + 1)
        self._batch_future = self._batch_pool.submit(_assemble_when_ready, source, batch_size, step + 1,
                                                     self.point_sampler)

    def _reserve(self, shard_ids: Sequence[int]) -> None:
        self._reserved += sum(self._shards[i].n_train for i in shard_ids)
        self.peak_resident_transitions = max(self.peak_resident_transitions, self.resident_transitions)

    def _build_window(
        self, key: tuple[int, int], spec: _Window, shared: dict[int, _ResidentShard]
    ) -> _ActiveWindow:
        """Read, verify and keep the training rows the window lacks; runs on the prefetch thread."""
        missing = [i for i in spec.shard_ids if i not in shared]
        loaded = dict(zip(missing, self._read_pool.map(self._read_train_rows, missing), strict=True))
        self.shards_loaded += len(loaded)
        shards = tuple(shared[i] if i in shared else loaded[i] for i in spec.shard_ids)
        sizes = [self._shards[i].n_train for i in spec.shard_ids]
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        rows = np.random.default_rng([self.seed, _ROW_ORDER_STREAM, *key]).permutation(int(offsets[-1]))
        first_step = key[0] * self._schedule.steps_per_epoch + spec.first_step
        return _ActiveWindow(key, spec.shard_ids, shards, offsets, rows, first_step, spec.n_steps)

    def _train_blocks(self, ref: _ShardRef) -> list[EpisodeBlock]:
        """The shard's episode blocks that belong to the training split, as stored."""
        dataset = self.datasets[ref.dataset_index]
        source = dataset.meta.source
        return [b for b in dataset.read_shard(dataset.shards[ref.shard_index])
                if (source, b.episode_id) not in self._validation_keys]

    def _read_train_rows(self, shard_id: int) -> _ResidentShard:
        ref = self._shards[shard_id]
        blocks = self._train_blocks(ref)
        arrays = {key: np.concatenate([getattr(b, key) for b in blocks]) for key in _BATCH_KEYS}
        episode_id = np.concatenate([np.full(b.n_transitions, b.episode_id, dtype=np.int64) for b in blocks])
        step_index = np.concatenate([b.step for b in blocks]).astype(np.int64)
        arrays["action"] = chunk_actions(arrays["action"], episode_id, self.config.action_chunk)
        return _ResidentShard(arrays, episode_id, step_index, ref.dataset_index)


def chunk_actions(action: np.ndarray, episode_id: np.ndarray, chunk: int) -> np.ndarray:
    """(n, A) actions of whole episodes stored one after another -> (n, chunk, A): each row's action and
    the next ``chunk - 1`` of its episode, the episode's last action repeated past its end (the expert
    holds still there). ``chunk`` 1 returns the actions unchanged."""
    if chunk == 1:
        return action
    rows = np.arange(len(action))
    chunked = np.empty((len(action), chunk, action.shape[1]), dtype=action.dtype)
    current = rows
    for offset in range(chunk):
        ahead = np.minimum(rows + offset, len(action) - 1)
        current = np.where(episode_id[ahead] == episode_id, ahead, current)
        chunked[:, offset] = action[current]
    return chunked


def _assemble(window: _ActiveWindow, batch_size: int, step: int, sampler: PointSampler
              ) -> dict[str, np.ndarray]:
    """Gather the rows of ``step`` from the window's shards into float32 arrays, with their ids."""
    n_rows = int(window.offsets[-1])
    index_in_window = step - window.first_step
    positions = (index_in_window * batch_size + np.arange(batch_size, dtype=np.int64)) % n_rows
    rows = window.row_order[positions]
    shard_of = np.searchsorted(window.offsets, rows, side="right") - 1
    local = rows - window.offsets[shard_of]
    first = window.shards[0].arrays
    batch = {key: np.empty((batch_size, *first[key].shape[1:]), dtype=np.float32) for key in _BATCH_KEYS}
    episode_id = np.empty(batch_size, dtype=np.int64)
    step_index = np.empty(batch_size, dtype=np.int64)
    dataset_index = np.empty(batch_size, dtype=np.int64)
    for position, shard in enumerate(window.shards):
        selected = np.flatnonzero(shard_of == position)
        if selected.size == 0:
            continue
        picked = local[selected]
        for key in _BATCH_KEYS:
            batch[key][selected] = shard.arrays[key][picked]
        episode_id[selected] = shard.episode_id[picked]
        step_index[selected] = shard.step_index[picked]
        dataset_index[selected] = shard.dataset_index
    sampler.train(batch, step)
    batch.update(episode_id=episode_id, step_index=step_index, dataset_index=dataset_index)
    return batch


def _assemble_when_ready(
    source: _ActiveWindow | Future[_ActiveWindow], batch_size: int, step: int, sampler: PointSampler
) -> dict[str, np.ndarray]:
    window = source.result() if isinstance(source, Future) else source
    return _assemble(window, batch_size, step, sampler)


def _as_batch(joined: dict[str, np.ndarray], size: int, include_ids: bool) -> dict[str, np.ndarray]:
    batch = {key: joined[key][:size].astype(np.float32) for key in _BATCH_KEYS}
    if include_ids:
        batch.update({key: joined[key][:size] for key in _ID_KEYS})
    return batch
