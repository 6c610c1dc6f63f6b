"""Reader (and a small writer) for the official ManiSkill2 demo format: ``trajectory.h5`` + ``.json``.

The layout is the one ManiSkill2 0.5.3's ``RecordEpisode`` writes and its ``replay_trajectory`` reads:

- json: ``env_info`` {env_id, max_episode_steps, env_kwargs (incl. control_mode)} and ``episodes``, a list
  of {episode_id, episode_seed, reset_kwargs, control_mode, elapsed_steps, info, ...};
- h5: one group ``traj_{episode_id}`` per episode with ``actions`` (T, A) float32, ``success`` (T,) bool,
  and the simulator state: ``env_init_state`` (D,) for soft-body (MPM) tasks, whose full per-step state
  is too large to store, or ``env_states`` (T+1, D) for rigid tasks (some files carry both).

Episodes are read lazily, one at a time, because per-step env states can be large; ``validate`` checks
every episode before a long conversion starts so that a broken file fails early and names the episode.
"""

from __future__ import annotations

import gzip
import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from common.errors import UserError

_GROUP_PREFIX = "traj_"
_STATE_ROWS_PER_READ = 64  # bounds memory while checking large env_states datasets
_JSON_RECORD_FIELDS = ("episode_id", "episode_seed", "reset_kwargs", "control_mode", "elapsed_steps")


class DemoError(UserError, ValueError):
    """A demo file that cannot be used; the message names the file and, where known, the episode."""


@dataclass(frozen=True)
class Episode:
    """One recorded episode: what a replay needs to reproduce it, and what the recorder saw.

    ``initial_state`` is always present (``env_init_state``, else ``env_states[0]``); ``env_states``
    (T+1, D) is loaded only on request because soft-body states are large.
    """

    episode_id: int
    episode_seed: int | None
    reset_kwargs: dict[str, Any]
    control_mode: str | None
    actions: np.ndarray
    success: np.ndarray
    initial_state: np.ndarray
    env_states: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def succeeded(self) -> bool:
        """Whether the recorded episode ended in success (the last step's flag)."""
        return bool(self.success[-1]) if self.n_steps else False

    def reset_args(self) -> tuple[int | None, dict[str, Any]]:
        """``(seed, options)`` for ``env.reset(seed=..., options=...)``, as ManiSkill2's replay does it."""
        options = dict(self.reset_kwargs)
        seed = options.pop("seed", self.episode_seed)
        return seed, options


@dataclass(frozen=True)
class DemoSummary:
    """What ``validate`` found in a file that passed."""

    n_episodes: int
    n_transitions: int
    action_dim: int
    state_dims: tuple[int, ...]  # the simulator state's sizes: soft-body ones vary with the particle count


def _load_json(path: Path) -> dict[str, Any]:
    try:
        if path.suffix == ".gz":
            with gzip.open(path, "rt") as handle:
                return json.load(handle)
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, EOFError) as exc:
        raise DemoError(f"{path}: not a readable demo json ({exc}); re-download or regenerate it") from None


def _find_demo_files(path: Path) -> tuple[Path, Path]:
    if path.is_dir():
        candidates = sorted(path.glob("*.h5"))
        if len(candidates) != 1:
            found = ", ".join(p.name for p in candidates) or "none"
            raise DemoError(
                f"{path}: expected exactly one .h5 demo file in the folder (found {found}); "
                "pass the .h5 file itself"
            )
        path = candidates[0]
    if not path.is_file():
        raise DemoError(f"{path}: demo file does not exist")
    if path.suffix != ".h5":
        raise DemoError(f"{path}: expected a trajectory .h5 file next to its .json")
    for json_path in (path.with_suffix(".json"), path.with_suffix(".json.gz")):
        if json_path.is_file():
            return path, json_path
    raise DemoError(
        f"{path}: the matching {path.with_suffix('.json').name} is missing; "
        "both files of a demo set are needed"
    )


class DemoSet:
    """An open demo file pair. Iterate for episodes in json order, index by episode id."""

    def __init__(self, h5_path: Path, json_path: Path):
        self.h5_path = h5_path
        self.json_path = json_path
        document = _load_json(json_path)
        env_info = document.get("env_info") if isinstance(document, dict) else None
        records = document.get("episodes") if isinstance(document, dict) else None
        if not isinstance(env_info, dict) or not isinstance(records, list):
            raise DemoError(f"{json_path}: missing env_info or episodes; not a ManiSkill2 demo json")
        if "env_id" not in env_info:
            raise DemoError(f"{json_path}: env_info has no env_id")
        self.env_id: str = env_info["env_id"]
        self.max_episode_steps: int | None = env_info.get("max_episode_steps")
        self.env_kwargs: dict[str, Any] = dict(env_info.get("env_kwargs") or {})
        self._records: dict[int, dict[str, Any]] = {}
        for position, record in enumerate(records):
            if not isinstance(record, dict) or not isinstance(record.get("episode_id"), int):
                raise DemoError(f"{json_path}: episode record #{position} has no integer episode_id")
            episode_id = record["episode_id"]
            if episode_id in self._records:
                raise DemoError(f"{json_path}: episode {episode_id} is listed twice")
            self._records[episode_id] = record
        try:
            self._h5 = h5py.File(h5_path, "r")
        except OSError as exc:
            raise DemoError(
                f"{h5_path}: not a readable HDF5 file ({exc}); it may be truncated or corrupt, "
                "re-download or regenerate it"
            ) from None

    @property
    def control_mode(self) -> str | None:
        """The control mode the actions were recorded in (env kwargs, else the first episode's)."""
        mode = self.env_kwargs.get("control_mode")
        if mode is None and self._records:
            mode = next(iter(self._records.values())).get("control_mode")
        return mode

    @property
    def episode_ids(self) -> list[int]:
        return list(self._records)

    def __len__(self) -> int:
        return len(self._records)

    def __contains__(self, episode_id: object) -> bool:
        return episode_id in self._records

    def __iter__(self) -> Iterator[Episode]:
        return self.episodes()

    def __getitem__(self, episode_id: int) -> Episode:
        return self.episode(episode_id)

    def episodes(self, with_env_states: bool = False) -> Iterator[Episode]:
        for episode_id in self._records:
            yield self.episode(episode_id, with_env_states=with_env_states)

    def episode(self, episode_id: int, with_env_states: bool = False) -> Episode:
        """Read one episode; ``DemoError`` names it if its data is missing or unreadable."""
        if episode_id not in self._records:
            raise DemoError(f"{self.json_path}: no episode {episode_id} (file has {len(self)} episodes)")
        record = self._records[episode_id]
        group = self._group(episode_id)
        try:
            actions = np.asarray(group["actions"][()], dtype=np.float32)
            success = np.asarray(group["success"][()], dtype=bool)
            if "env_init_state" in group:
                initial_state = np.asarray(group["env_init_state"][()], dtype=np.float32)
            else:
                initial_state = np.asarray(group["env_states"][0], dtype=np.float32)
            env_states = None
            if with_env_states and "env_states" in group:
                env_states = np.asarray(group["env_states"][()], dtype=np.float32)
        except (KeyError, OSError, ValueError, IndexError) as exc:
            raise self._error(episode_id, f"unreadable ({exc}); run validate() for details") from None
        return Episode(
            episode_id=episode_id,
            episode_seed=record.get("episode_seed"),
            reset_kwargs=dict(record.get("reset_kwargs") or {}),
            control_mode=record.get("control_mode", self.control_mode),
            actions=actions,
            success=success,
            initial_state=initial_state,
            env_states=env_states,
            info={k: v for k, v in record.items() if k not in _JSON_RECORD_FIELDS},
        )

    def check_episode(self, episode_id: int) -> str | None:
        """The first problem with one episode's data, or None; lets a converter skip broken episodes."""
        try:
            self._check_episode(episode_id)
        except DemoError as exc:
            return str(exc)
        return None

    def validate(self) -> DemoSummary:
        """Check every episode (datasets present, lengths consistent, values finite) before converting.

        Raises DemoError naming the file and the first broken episode, with the count of the others.
        """
        problems: list[tuple[str, str]] = []
        action_dims: set[int] = set()
        state_dims: set[int] = set()
        n_transitions = 0
        for episode_id in self._records:
            try:
                n_steps, action_dim, state_dim = self._check_episode(episode_id)
            except DemoError as exc:
                problems.append((str(episode_id), str(exc)))
                continue
            n_transitions += n_steps
            action_dims.add(action_dim)
            state_dims.add(state_dim)
        listed = {f"{_GROUP_PREFIX}{episode_id}" for episode_id in self._records}
        for name in sorted(set(self._h5.keys()) - listed):
            problems.append((name, f"{self.h5_path}: group {name} has no record in {self.json_path.name}"))
        if problems:
            first = problems[0][1]
            others = [label for label, _ in problems[1:]]
            more = f" (and {len(others)} more broken: {', '.join(others[:10])})" if others else ""
            raise DemoError(first + more)
        if len(action_dims) > 1:
            dims = sorted(action_dims)
            raise DemoError(f"{self.h5_path}: episodes disagree on the action dimension ({dims})")
        if not self._records:
            raise DemoError(f"{self.json_path}: the file lists no episodes")
        return DemoSummary(len(self), n_transitions, action_dims.pop(), tuple(sorted(state_dims)))

    def close(self) -> None:
        self._h5.close()

    def __enter__(self) -> DemoSet:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _group(self, episode_id: int) -> h5py.Group:
        name = f"{_GROUP_PREFIX}{episode_id}"
        if name not in self._h5:
            raise self._error(episode_id, f"group {name} is missing from the h5 file")
        return self._h5[name]

    def _error(self, episode_id: int, problem: str) -> DemoError:
        return DemoError(f"{self.h5_path}: episode {episode_id}: {problem}")

    def _check_episode(self, episode_id: int) -> tuple[int, int, int]:
        group = self._group(episode_id)
        for name in ("actions", "success"):
            if name not in group:
                raise self._error(episode_id, f"dataset {name} is missing")
        if "env_init_state" not in group and "env_states" not in group:
            raise self._error(episode_id, "neither env_init_state nor env_states is stored")
        try:
            actions = group["actions"][()]
            success = group["success"][()]
        except OSError as exc:
            raise self._error(episode_id, f"unreadable data ({exc}); the file may be corrupt") from None
        if actions.ndim != 2:
            raise self._error(episode_id, f"actions should be (T, A), got shape {actions.shape}")
        n_steps = actions.shape[0]
        if success.shape != (n_steps,):
            raise self._error(episode_id, f"success has shape {success.shape}, expected ({n_steps},)")
        if not np.all(np.isfinite(actions)):
            raise self._error(episode_id, "actions contain NaN or inf")
        elapsed = self._records[episode_id].get("elapsed_steps")
        if elapsed is not None and elapsed != n_steps:
            raise self._error(episode_id, f"json says {elapsed} steps but h5 stores {n_steps} actions")
        state_dim = -1
        if "env_init_state" in group:
            state_dim = self._check_states(episode_id, group["env_init_state"], None, "env_init_state")
        if "env_states" in group:
            states_dim = self._check_states(episode_id, group["env_states"], n_steps + 1, "env_states")
            if state_dim not in (-1, states_dim):
                raise self._error(episode_id, "env_init_state and env_states differ in size")
            state_dim = states_dim
        return n_steps, actions.shape[1], state_dim

    def _check_states(self, episode_id: int, dataset: h5py.Dataset, rows: int | None, name: str) -> int:
        expected_ndim = 1 if rows is None else 2
        if dataset.ndim != expected_ndim or (rows is not None and dataset.shape[0] != rows):
            want = "(D,)" if rows is None else f"({rows}, D) for T={rows - 1} actions"
            raise self._error(episode_id, f"{name} has shape {dataset.shape}, expected {want}")
        try:
            if rows is None:
                finite = bool(np.all(np.isfinite(dataset[()])))
            else:
                finite = all(
                    np.all(np.isfinite(dataset[start : start + _STATE_ROWS_PER_READ]))
                    for start in range(0, rows, _STATE_ROWS_PER_READ)
                )
        except OSError as exc:
            raise self._error(episode_id, f"{name} unreadable ({exc}); the file may be corrupt") from None
        if not finite:
            raise self._error(episode_id, f"{name} contains NaN or inf")
        return int(dataset.shape[-1])


def open_demos(path: str | Path, expect_env_id: str | None = None) -> DemoSet:
    """Open ``trajectory.h5`` (or a folder holding one) with its json.

    ``expect_env_id`` guards against converting demos of one task for another: a mismatch is a DemoError.
    """
    h5_path, json_path = _find_demo_files(Path(path))
    demos = DemoSet(h5_path, json_path)
    if expect_env_id is not None and demos.env_id != expect_env_id:
        demos.close()
        raise DemoError(
            f"{h5_path}: demos were recorded for {demos.env_id}, not {expect_env_id}; "
            f"pass the demo file for {expect_env_id}"
        )
    return demos


def write_demos(
    h5_path: str | Path,
    env_id: str,
    episodes: Sequence[Episode],
    *,
    max_episode_steps: int | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    store_env_states: bool = False,
) -> Path:
    """Write episodes in RecordEpisode's layout (for tests and tools; real experts use RecordEpisode).

    Soft-body files store ``env_init_state`` only; ``store_env_states`` also writes ``env_states``
    (rigid-task layout) for episodes that carry them.
    """
    h5_path = Path(h5_path)
    h5_path.parent.mkdir(parents=True, exist_ok=True)
    kwargs = dict(env_kwargs or {})
    if episodes and "control_mode" not in kwargs:
        kwargs["control_mode"] = episodes[0].control_mode
    records = []
    with h5py.File(h5_path, "w") as h5:
        for episode in episodes:
            group = h5.create_group(f"{_GROUP_PREFIX}{episode.episode_id}", track_order=True)
            group.create_dataset("actions", data=np.asarray(episode.actions, dtype=np.float32))
            group.create_dataset("success", data=np.asarray(episode.success, dtype=bool))
            if store_env_states and episode.env_states is not None:
                group.create_dataset("env_states", data=np.asarray(episode.env_states, dtype=np.float32))
            else:
                group.create_dataset("env_init_state", data=np.asarray(episode.initial_state, np.float32))
            records.append(
                {
                    "episode_id": episode.episode_id,
                    "episode_seed": episode.episode_seed,
                    "reset_kwargs": episode.reset_kwargs,
                    "control_mode": episode.control_mode,
                    "elapsed_steps": episode.n_steps,
                    **episode.info,
                }
            )
    document = {
        "env_info": {"env_id": env_id, "max_episode_steps": max_episode_steps, "env_kwargs": kwargs},
        "episodes": records,
    }
    h5_path.with_suffix(".json").write_text(json.dumps(document, indent=2))
    return h5_path
