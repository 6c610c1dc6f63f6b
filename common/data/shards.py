"""Shard format for processed demo transitions: msgpack, no pickle, zstd-compressed, self-describing.

A dataset is a folder of shard files plus ``manifest.json``. A shard file is a msgpack stream of maps:

1. header: ``kind="header"``, format name, schema version, the dataset meta (task, control mode, obs
   frame, n_points, ...), per column its stored dtype, per-transition shape and byte-shuffle flag, the
   zstd level and the measured float16 round-off;
2. one block per episode: ``kind="episode"``, episode id, transition count, and per column the
   column's bytes (all transitions of the episode, C order), optionally byte-shuffled, zstd-compressed
   with a frame checksum; column blocks instead of per-transition maps keep coding vectorised;
3. trailer: ``kind="end"`` with the counts, so a file cut at a block boundary is still caught.

Columns: ``xyz`` (P, 3), ``rgb`` (P, 3), ``state`` (S,), ``action`` (A,), ``step`` (), ``done`` (),
``success`` (); P is n_points, or 2 * n_points with goal clouds, plus ``goal_points`` goal-marker points
at the end. ``n_points`` is what is stored; the loader may resample fewer per batch.

Schema version 2 adds to the meta ``goal_points`` and the layouts of the state and the action (which
dimensions are qvel, which is the gripper); version 1 shards still read, with no goal points and empty
layouts. xyz (snapped to a 2^-11 m grid) and rgb
are stored as float16 when the round-off measured on the shard is below 1 mm and 1/255; otherwise as
float32. Either way the header records the dtype.

Shards and the manifest are written to a temporary file and renamed, so a crash leaves only complete
files; the manifest (rewritten after every shard) is what makes a conversion resumable.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zstandard

from common.atomic import sweep_temp_files, write_atomically
from common.errors import UserError

SCHEMA_VERSION = 2
READABLE_SCHEMA_VERSIONS = (1, 2)
SHARD_FORMAT = "gp2e-shard"
DATASET_FORMAT = "gp2e-dataset"
MANIFEST_NAME = "manifest.json"
XYZ_TOLERANCE_M = 1e-3
RGB_TOLERANCE = 1.0 / 255.0
XYZ_GRID_M = 2.0**-11  # 0.49 mm grid for float16 xyz: round-off <= 0.25 mm below 1 m, < 0.75 mm below 2 m
GOAL_RGB = -1.0

_SHARD_PATTERN = re.compile(r"shard-(\d{5})\.msgpack")
_OBS_KEYS = ("xyz", "rgb", "state")
_COLUMNS = ("xyz", "rgb", "state", "action", "step", "done", "success")
_HALF = ("xyz", "rgb")  # stored as float16 when the shard's measured round-off allows it
_UNSHUFFLED = frozenset({"rgb"})  # float16 colour levels compress better with their two bytes together
_COMPATIBILITY_FIELDS = (
    "task",
    "control_mode",
    "obs_frame",
    "n_points",
    "goal_cloud",
    "goal_points",
    "state_dim",
    "action_dim",
    "action_low",
    "action_high",
)


class ShardError(UserError, ValueError):
    """A dataset or shard that cannot be used; names the file and, where known, the episode."""

    def __init__(self, message: str, path: Path | None = None, episode_id: int | None = None):
        super().__init__(message)
        self.path = path
        self.episode_id = episode_id


@dataclass(frozen=True)
class DatasetMeta:
    """What every transition of a dataset shares; datasets that differ here must not be mixed."""

    task: str
    control_mode: str
    obs_frame: str
    n_points: int
    state_dim: int
    action_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    goal_cloud: bool = False
    source: str = ""  # the demo file the episodes came from; (source, episode_id) names an episode
    goal_points: int = 0
    # (name, size) pieces of the state and of the action, in order; empty in version 1 shards.
    state_layout: tuple[tuple[str, int], ...] = ()
    action_layout: tuple[tuple[str, int], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "action_low", tuple(float(v) for v in self.action_low))
        object.__setattr__(self, "action_high", tuple(float(v) for v in self.action_high))
        for name, total in (("state_layout", self.state_dim), ("action_layout", self.action_dim)):
            layout = tuple((str(piece), int(size)) for piece, size in getattr(self, name))
            object.__setattr__(self, name, layout)
            if layout and sum(size for _, size in layout) != total:
                raise ValueError(f"{name} {layout} does not add up to {total} dimensions")
        if not isinstance(self.goal_points, int) or self.goal_points < 0:
            raise ValueError(f"goal_points must be a non-negative integer, got {self.goal_points!r}")
        for name in ("n_points", "state_dim", "action_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name in ("action_low", "action_high"):
            if len(getattr(self, name)) != self.action_dim:
                raise ValueError(
                    f"{name} has {len(getattr(self, name))} values, action_dim is {self.action_dim}"
                )
        if any(lo > hi for lo, hi in zip(self.action_low, self.action_high, strict=True)):
            raise ValueError("action_low must not exceed action_high")

    @property
    def points_per_obs(self) -> int:
        return self.n_points * (2 if self.goal_cloud else 1) + self.goal_points

    def dims_of(self, layout: str, piece: str) -> tuple[int, ...]:
        """The dimensions of ``piece`` (e.g. "qvel") in the state or action layout; () if absent."""
        start = 0
        for name, size in getattr(self, f"{layout}_layout"):
            if name == piece:
                return tuple(range(start, start + size))
            start += size
        return ()

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["action_low"] = list(self.action_low)
        data["action_high"] = list(self.action_high)
        for name in ("state_layout", "action_layout"):
            data[name] = [[piece, size] for piece, size in getattr(self, name)]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DatasetMeta:
        """Fields added in schema version 2 take their defaults when a version 1 meta lacks them."""
        optional = {"goal_points", "state_layout", "action_layout"}
        return cls(**{name: data[name] for name in cls.__dataclass_fields__
                      if name in data or name not in optional})


@dataclass(frozen=True)
class ShardInfo:
    """A completed shard as the manifest lists it."""

    file: str
    sha256: str
    n_bytes: int
    n_transitions: int
    episodes: tuple[tuple[int, int], ...]  # (episode_id, n_transitions), in file order
    dtypes: Mapping[str, str]
    max_abs_error: Mapping[str, float]

    def to_dict(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "sha256": self.sha256,
            "n_bytes": self.n_bytes,
            "n_transitions": self.n_transitions,
            "n_episodes": len(self.episodes),
            "episodes": [{"episode_id": e, "n_transitions": n} for e, n in self.episodes],
            "dtypes": dict(self.dtypes),
            "max_abs_error": dict(self.max_abs_error),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ShardInfo:
        return cls(
            file=data["file"],
            sha256=data["sha256"],
            n_bytes=int(data["n_bytes"]),
            n_transitions=int(data["n_transitions"]),
            episodes=tuple((int(e["episode_id"]), int(e["n_transitions"])) for e in data["episodes"]),
            dtypes=dict(data["dtypes"]),
            max_abs_error=dict(data["max_abs_error"]),
        )


@dataclass(frozen=True)
class EpisodeBlock:
    """One episode's transitions as stored (xyz/rgb may be float16: cast where float32 is needed)."""

    episode_id: int
    xyz: np.ndarray
    rgb: np.ndarray
    state: np.ndarray
    action: np.ndarray
    step: np.ndarray
    done: np.ndarray
    success: np.ndarray

    @property
    def n_transitions(self) -> int:
        return int(self.action.shape[0])

    @property
    def n_bytes(self) -> int:
        """Bytes of its arrays as held here (float32 clouds), before float16 storage and compression."""
        columns = (self.xyz, self.rgb, self.state, self.action, self.step, self.done, self.success)
        return sum(column.nbytes for column in columns)


def stack_observations(observations: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack per-step processed observations ({xyz, rgb, state}) into the column arrays add_episode takes."""
    return {key: np.stack([obs[key] for obs in observations]) for key in _OBS_KEYS}


def _byte_shuffle(array: np.ndarray) -> bytes:
    """Group the i-th bytes of all values together: sign and exponent bytes then compress far better."""
    raw = np.ascontiguousarray(array).view(np.uint8).reshape(-1, array.dtype.itemsize)
    return raw.T.tobytes()


def _byte_unshuffle(data: bytes, dtype: np.dtype, count: int) -> np.ndarray:
    planes = np.frombuffer(data, dtype=np.uint8).reshape(dtype.itemsize, count)
    return np.ascontiguousarray(planes.T).view(dtype).reshape(count)


def _half_precision(name: str, array: np.ndarray) -> np.ndarray:
    """The float16 form of an xyz or rgb column.

    xyz is first snapped to XYZ_GRID_M: below 1 m that is no coarser than float16 is at 0.5-1 m, and it
    stops float16 spending bits on sub-0.1 mm precision near the origin, which compress badly and which
    a 1 mm tolerance cannot use (about 13% smaller xyz columns on scene-like clouds).
    """
    if name == "xyz":
        array = np.round(array * (1.0 / XYZ_GRID_M)) * XYZ_GRID_M
    with np.errstate(over="ignore"):
        return array.astype(np.float16)


def _half_precision_error(name: str, arrays: Sequence[np.ndarray]) -> float:
    worst = 0.0
    for array in arrays:
        if array.size:
            with np.errstate(invalid="ignore"):
                error = np.abs(_half_precision(name, array).astype(np.float32) - array)
            worst = max(worst, float(np.nan_to_num(error, nan=np.inf).max()))
    return worst


def encode_shard(
    meta: DatasetMeta, episodes: Sequence[EpisodeBlock], compression_level: int = 9
) -> tuple[bytes, dict[str, Any]]:
    """Serialise complete episodes (float32 obs) into shard bytes, choosing float16 where it is safe.

    Returns the bytes and the header written into them.
    """
    max_error = {name: _half_precision_error(name, [getattr(e, name) for e in episodes]) for name in _HALF}
    tolerance = {"xyz": XYZ_TOLERANCE_M, "rgb": RGB_TOLERANCE}
    dtypes = {name: np.dtype("<f2" if max_error[name] < tolerance[name] else "<f4") for name in _HALF}
    dtypes.update(
        state=np.dtype("<f4"),
        action=np.dtype("<f4"),
        step=np.dtype("<i4"),
        done=np.dtype("|b1"),
        success=np.dtype("|b1"),
    )
    points = meta.points_per_obs
    shapes = {
        "xyz": [points, 3],
        "rgb": [points, 3],
        "state": [meta.state_dim],
        "action": [meta.action_dim],
        "step": [],
        "done": [],
        "success": [],
    }
    header = {
        "kind": "header",
        "format": SHARD_FORMAT,
        "schema_version": SCHEMA_VERSION,
        "meta": meta.to_dict(),
        "columns": {
            name: {"dtype": dtypes[name].str, "shape": shapes[name], "byte_shuffle": name not in _UNSHUFFLED}
            for name in _COLUMNS
        },
        "compression": {"codec": "zstd", "level": compression_level},
        "xyz_grid_m": XYZ_GRID_M if dtypes["xyz"].itemsize == 2 else None,
        "max_abs_error": {
            name: (max_error[name] if dtypes[name].itemsize == 2 else 0.0) for name in max_error
        },
    }
    compressor = zstandard.ZstdCompressor(level=compression_level, write_checksum=True)
    packer = msgpack.Packer(use_bin_type=True)
    parts = [packer.pack(header)]
    n_transitions = 0
    for episode in episodes:
        columns = {}
        for name in _COLUMNS:
            array = getattr(episode, name)
            stored = _half_precision(name, array) if dtypes[name].itemsize == 2 and name in _HALF else array
            stored = stored.astype(dtypes[name], copy=False)
            columns[name] = compressor.compress(
                stored.tobytes() if name in _UNSHUFFLED else _byte_shuffle(stored)
            )
        parts.append(
            packer.pack(
                {
                    "kind": "episode",
                    "episode_id": episode.episode_id,
                    "n_transitions": episode.n_transitions,
                    "columns": columns,
                }
            )
        )
        n_transitions += episode.n_transitions
    parts.append(packer.pack({"kind": "end", "n_episodes": len(episodes), "n_transitions": n_transitions}))
    return b"".join(parts), header


def decode_shard(data: bytes, path: Path) -> tuple[dict[str, Any], list[EpisodeBlock]]:
    """Parse shard bytes into (header, episode blocks); any damage is a ShardError naming the file."""
    blocks: list[EpisodeBlock] = []
    header = _decode_into(data, path, blocks)
    return header, blocks


def _decode_into(data: bytes, path: Path, blocks: list[EpisodeBlock]) -> dict[str, Any]:
    """Decode into ``blocks`` as it goes, so after an error the caller knows how far the file was sound."""
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=max(len(data), 1))
    unpacker.feed(data)
    episode_id: int | None = None
    try:
        header = next(unpacker, None)
        if (
            not isinstance(header, dict)
            or header.get("kind") != "header"
            or header.get("format") != SHARD_FORMAT
        ):
            raise ShardError(f"{path}: not a {SHARD_FORMAT} file (no shard header)", path)
        if header.get("schema_version") not in READABLE_SCHEMA_VERSIONS:
            raise ShardError(
                f"{path}: shard schema version {header.get('schema_version')} is not supported "
                f"(this code reads versions {READABLE_SCHEMA_VERSIONS}); reconvert the demos",
                path,
            )
        columns = {
            name: (np.dtype(spec["dtype"]), tuple(spec["shape"]), bool(spec["byte_shuffle"]))
            for name, spec in header["columns"].items()
        }
        decompressor = zstandard.ZstdDecompressor()
        trailer = None
        for item in unpacker:
            if item.get("kind") == "end":
                trailer = item
                break
            episode_id = int(item["episode_id"])
            count = int(item["n_transitions"])
            arrays = {}
            for name in _COLUMNS:
                dtype, shape, shuffled = columns[name]
                values = count * int(np.prod(shape, dtype=np.int64))
                raw = decompressor.decompress(item["columns"][name], max_output_size=values * dtype.itemsize)
                if len(raw) != values * dtype.itemsize:
                    raise ShardError(
                        f"{path}: column {name} of episode {episode_id} has the wrong size", path, episode_id
                    )
                flat = _byte_unshuffle(raw, dtype, values) if shuffled else np.frombuffer(raw, dtype)
                arrays[name] = flat.reshape((count, *shape))
            blocks.append(EpisodeBlock(episode_id=episode_id, **arrays))
            episode_id = None
    except ShardError:
        raise
    except Exception as exc:  # msgpack, zstd and malformed-map errors all mean the same: damaged file
        where = f" in the block of episode {episode_id}" if episode_id is not None else ""
        raise ShardError(
            f"{path}: corrupt shard{where} ({type(exc).__name__}: {exc}); reconvert it", path, episode_id
        ) from None
    if trailer is None or unpacker.tell() != len(data):
        raise ShardError(
            f"{path}: truncated shard (ends after {len(blocks)} complete episodes); reconvert it", path
        )
    if trailer.get("n_episodes") != len(blocks) or trailer.get("n_transitions") != sum(
        b.n_transitions for b in blocks
    ):
        raise ShardError(f"{path}: shard trailer counts do not match its episodes; reconvert it", path)
    return header


def _header_meta(header: Mapping[str, Any], path: Path) -> DatasetMeta:
    try:
        return DatasetMeta.from_dict(header["meta"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ShardError(
            f"{path}: shard header has no valid dataset meta ({exc}); reconvert it", path
        ) from None


def _check_episode_arrays(
    meta: DatasetMeta,
    episode_id: int,
    obs: Mapping[str, np.ndarray],
    actions: np.ndarray,
    success: np.ndarray,
    done: np.ndarray | None,
) -> EpisodeBlock:
    missing = [key for key in _OBS_KEYS if key not in obs]
    if missing:
        raise ValueError(
            f"episode {episode_id}: observations lack {', '.join(missing)} "
            f"(expected keys {', '.join(_OBS_KEYS)})"
        )
    actions = np.array(actions, dtype=np.float32)
    if actions.ndim != 2 or actions.shape[1] != meta.action_dim or actions.shape[0] == 0:
        raise ValueError(
            f"episode {episode_id}: actions should be (T>0, {meta.action_dim}), got {actions.shape}"
        )
    n_steps = actions.shape[0]
    points = meta.points_per_obs
    expected = {"xyz": (n_steps, points, 3), "rgb": (n_steps, points, 3), "state": (n_steps, meta.state_dim)}
    arrays = {}
    for key, shape in expected.items():
        array = np.array(obs[key], dtype=np.float32)
        if array.shape != shape:
            hint = (
                " (pass the T observations before each action, not the final one)"
                if array.shape[:1] == (n_steps + 1,)
                else ""
            )
            raise ValueError(
                f"episode {episode_id}: obs {key} has shape {array.shape}, expected {shape}{hint}"
            )
        if not np.all(np.isfinite(array)):
            raise ValueError(f"episode {episode_id}: obs {key} contains NaN or inf")
        arrays[key] = array
    rgb = arrays["rgb"]
    if not np.all(((rgb >= 0.0) & (rgb <= 1.0)) | (rgb == GOAL_RGB)):
        raise ValueError(f"episode {episode_id}: rgb must lie in [0, 1] (or be -1 for goal points)")
    if not np.all(np.isfinite(actions)):
        raise ValueError(f"episode {episode_id}: actions contain NaN or inf")
    if done is None:
        done = np.arange(n_steps) == n_steps - 1
    flags = {}
    for name, values in (("success", success), ("done", done)):
        values = np.asarray(values, dtype=bool)
        if values.shape != (n_steps,):
            raise ValueError(f"episode {episode_id}: {name} has shape {values.shape}, expected ({n_steps},)")
        flags[name] = values
    return EpisodeBlock(
        episode_id=int(episode_id), action=actions, step=np.arange(n_steps, dtype=np.int32), **arrays, **flags
    )


class DatasetWriter:
    """Writes episodes into shards and keeps the manifest current.

    A shard closes after the episode that brings it to ``transitions_per_shard`` transitions or to
    ``bytes_per_shard`` bytes of arrays (before compression), whichever comes first. The byte bound is
    what keeps a slow conversion resumable: at the soft-body tasks' 1,200-2,400 points (29-58 kB a
    transition as float32) their shards close every episode or two, where a Pour-v0 run's few thousand
    transitions, an hour of simulation, would otherwise all wait in memory for one shard. At the
    canary's 256 points a shard holds about 1,300 transitions.

    Resumable: opening an existing folder with the same meta continues it; ``finished_episode_ids``
    says what a rerun can skip. Only episodes in completed (renamed) shards count: episodes still
    buffered when a process dies are simply converted again. Episodes are never split across shards,
    and the output depends only on the order of ``add_episode`` calls (add in episode-id order to get
    byte-identical output from a resumed and a clean run).
    """

    def __init__(
        self,
        out_dir: str | Path,
        meta: DatasetMeta,
        *,
        transitions_per_shard: int = 4096,
        bytes_per_shard: int = 8 * 2**20,
        compression_level: int = 9,
    ):
        if transitions_per_shard <= 0 or bytes_per_shard <= 0:
            raise ValueError(
                f"transitions_per_shard and bytes_per_shard must be positive, got {transitions_per_shard} "
                f"and {bytes_per_shard}"
            )
        self.out_dir = Path(out_dir)
        self.meta = meta
        self.transitions_per_shard = transitions_per_shard
        self.bytes_per_shard = bytes_per_shard
        self.compression_level = compression_level
        self.out_dir.mkdir(parents=True, exist_ok=True)
        sweep_temp_files(self.out_dir)
        self._shards: list[ShardInfo] = []
        self._excluded: dict[int, str] = {}
        self._pending: list[EpisodeBlock] = []
        self._load_existing()

    def _load_existing(self) -> None:
        manifest_path = self.out_dir / MANIFEST_NAME
        if manifest_path.exists():
            existing = Dataset(self.out_dir, _read_manifest(manifest_path))
            if existing.meta != self.meta:
                old, new = existing.meta.to_dict(), self.meta.to_dict()
                changed = [key for key in old if old[key] != new[key]]
                raise ShardError(
                    f"{self.out_dir} already holds a dataset with other settings "
                    f"({', '.join(changed)} differ); use another output folder or delete it",
                    manifest_path,
                )
            self._shards = list(existing.shards)
            self._excluded = dict(existing.excluded)
            for shard in self._shards:
                if not (self.out_dir / shard.file).is_file():
                    raise ShardError(
                        f"{self.out_dir / shard.file} is listed in the manifest but missing; "
                        "restore it or start the conversion in a new folder",
                        self.out_dir / shard.file,
                    )
        listed = {shard.file for shard in self._shards}
        for path in sorted(self.out_dir.glob("shard-*.msgpack")):
            if path.name not in listed:
                self._shards.append(self._adopt(path))

    def _adopt(self, path: Path) -> ShardInfo:
        """A shard renamed into place just before a crash, before the manifest recorded it."""
        data = path.read_bytes()
        header, blocks = decode_shard(data, path)
        if _header_meta(header, path) != self.meta:
            raise ShardError(f"{path} was written for other settings than this dataset; move it away", path)
        return _shard_info(path.name, data, header, blocks)

    def finished_episode_ids(self) -> set[int]:
        """Episodes in completed shards or excluded: a resumed conversion skips these."""
        done = {episode_id for shard in self._shards for episode_id, _ in shard.episodes}
        return done | set(self._excluded)

    def add_episode(
        self,
        episode_id: int,
        obs: Mapping[str, np.ndarray],
        actions: np.ndarray,
        success: np.ndarray,
        done: np.ndarray | None = None,
    ) -> None:
        """Add one episode: T observations (before each action), T actions, T success flags.

        ``done`` defaults to True on the last transition only. Bad shapes or values raise ValueError.
        """
        self._check_new(episode_id)
        block = _check_episode_arrays(self.meta, episode_id, obs, actions, success, done)
        self._pending.append(block)
        full = sum(b.n_transitions for b in self._pending) >= self.transitions_per_shard
        if full or sum(b.n_bytes for b in self._pending) >= self.bytes_per_shard:
            self.flush()

    def exclude_episode(self, episode_id: int, reason: str) -> None:
        """Record that an episode was left out and why (e.g. the converted replay no longer succeeds)."""
        self._check_new(episode_id)
        self._excluded[int(episode_id)] = str(reason)
        self._write_manifest(complete=False)

    def flush(self) -> None:
        """Write the buffered episodes as one shard now."""
        if not self._pending:
            return
        index = max((int(_SHARD_PATTERN.fullmatch(s.file).group(1)) for s in self._shards), default=-1) + 1
        path = self.out_dir / f"shard-{index:05d}.msgpack"
        data, header = encode_shard(self.meta, self._pending, self.compression_level)
        write_atomically(path, data)
        self._shards.append(_shard_info(path.name, data, header, self._pending))
        self._pending = []
        self._write_manifest(complete=False)

    def close(self) -> Path:
        """Flush and write the final manifest (marked complete); returns its path."""
        self.flush()
        return self._write_manifest(complete=True)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is None:
            self.close()

    def _check_new(self, episode_id: int) -> None:
        if not isinstance(episode_id, int | np.integer) or isinstance(episode_id, bool):
            raise ValueError(f"episode_id must be an integer, got {episode_id!r}")
        if episode_id in self.finished_episode_ids() or any(
            b.episode_id == episode_id for b in self._pending
        ):
            raise ValueError(
                f"episode {episode_id} is already in {self.out_dir}; "
                "skip the ids finished_episode_ids() returns"
            )

    def _write_manifest(self, complete: bool) -> Path:
        path = self.out_dir / MANIFEST_NAME
        manifest = _manifest_document(self.meta, self._shards, self._excluded, complete)
        write_atomically(path, (json.dumps(manifest, indent=1) + "\n").encode())
        return path


def _shard_info(
    name: str, data: bytes, header: Mapping[str, Any], blocks: Sequence[EpisodeBlock]
) -> ShardInfo:
    return ShardInfo(
        file=name,
        sha256=hashlib.sha256(data).hexdigest(),
        n_bytes=len(data),
        n_transitions=sum(b.n_transitions for b in blocks),
        episodes=tuple((b.episode_id, b.n_transitions) for b in blocks),
        dtypes={name: np.dtype(spec["dtype"]).name for name, spec in header["columns"].items()},
        max_abs_error=dict(header["max_abs_error"]),
    )


def _manifest_document(
    meta: DatasetMeta, shards: Sequence[ShardInfo], excluded: Mapping[int, str], complete: bool
) -> dict[str, Any]:
    episode_ids = sorted(e for shard in shards for e, _ in shard.episodes)
    return {
        "format": DATASET_FORMAT,
        "schema_version": SCHEMA_VERSION,
        "complete": complete,
        "meta": meta.to_dict(),
        "points_per_obs": meta.points_per_obs,
        "n_shards": len(shards),
        "n_episodes": len(episode_ids),
        "n_transitions": sum(s.n_transitions for s in shards),
        "shards": [s.to_dict() for s in shards],
        "source_episode_ids": episode_ids,
        "excluded_episodes": [{"episode_id": e, "reason": excluded[e]} for e in sorted(excluded)],
    }


def _read_manifest(path: Path) -> dict[str, Any]:
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ShardError(f"{path}: unreadable manifest ({exc}); reconvert the dataset", path) from None
    if not isinstance(manifest, dict) or manifest.get("format") != DATASET_FORMAT:
        raise ShardError(f"{path}: not a {DATASET_FORMAT} manifest", path)
    if manifest.get("schema_version") not in READABLE_SCHEMA_VERSIONS:
        raise ShardError(
            f"{path}: dataset schema version {manifest.get('schema_version')} is not supported "
            f"(this code reads versions {READABLE_SCHEMA_VERSIONS}); reconvert the demos",
            path,
        )
    return manifest


class Dataset:
    """A converted dataset: the manifest's view, and shard reads that verify sha256 before decoding."""

    def __init__(self, root: Path, manifest: Mapping[str, Any]):
        self.root = root
        try:
            self.meta = DatasetMeta.from_dict(manifest["meta"])
            self.shards = [ShardInfo.from_dict(s) for s in manifest["shards"]]
            self.excluded = {int(e["episode_id"]): str(e["reason"]) for e in manifest["excluded_episodes"]}
        except (KeyError, TypeError, ValueError) as exc:
            raise ShardError(
                f"{root / MANIFEST_NAME}: malformed manifest ({exc}); reconvert the dataset",
                root / MANIFEST_NAME,
            ) from None
        self.complete = bool(manifest.get("complete"))
        self.episode_lengths = {e: n for shard in self.shards for e, n in shard.episodes}
        self._check_totals(manifest)

    def _check_totals(self, manifest: Mapping[str, Any]) -> None:
        """The manifest's totals must match its shard list: an edited manifest is refused, not half-read."""
        derived = {"n_shards": len(self.shards), "n_episodes": len(self.episode_lengths),
                   "n_transitions": self.n_transitions, "source_episode_ids": self.episode_ids}
        path = self.root / MANIFEST_NAME
        missing = [key for key in derived if key not in manifest]
        if missing:  # every manifest this project wrote has them; without them nothing checks the list
            raise ShardError(f"{path}: lacks {', '.join(missing)} (edited by hand?); reconvert the dataset",
                             path)
        wrong = [key for key, value in derived.items() if manifest[key] != value]
        if wrong:
            raise ShardError(
                f"{path}: {', '.join(wrong)} disagree with the shards it lists (edited by hand?); "
                "reconvert the dataset", path,
            )

    @property
    def n_transitions(self) -> int:
        return sum(shard.n_transitions for shard in self.shards)

    @property
    def episode_ids(self) -> list[int]:
        return sorted(self.episode_lengths)

    def read_shard(self, shard: ShardInfo) -> list[EpisodeBlock]:
        """Episodes of one shard, after checking its size, sha256, header and episode list."""
        path = self.root / shard.file
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ShardError(f"{path}: cannot read shard ({exc.strerror})", path) from None
        digest = hashlib.sha256(data).hexdigest()
        if len(data) != shard.n_bytes or digest != shard.sha256:
            raise self._damage_report(path, data, shard)
        header, blocks = decode_shard(data, path)
        if _header_meta(header, path) != self.meta:
            raise ShardError(
                f"{path}: shard was written for other settings than {self.root}; "
                "it does not belong to this dataset",
                path,
            )
        if tuple((b.episode_id, b.n_transitions) for b in blocks) != shard.episodes:
            raise ShardError(f"{path}: episodes differ from the manifest's list; reconvert the dataset", path)
        return blocks

    def episodes(self) -> Iterator[EpisodeBlock]:
        for shard in self.shards:
            yield from self.read_shard(shard)

    def verify(self) -> None:
        """Read every shard once (sha256 and full decode): a pre-flight check for a long training run."""
        for shard in self.shards:
            self.read_shard(shard)

    def _damage_report(self, path: Path, data: bytes, shard: ShardInfo) -> ShardError:
        """Name the first episode whose block no longer decodes as the manifest lists it, if any."""
        problem = (
            "is shorter than the manifest says (truncated)"
            if len(data) < shard.n_bytes
            else "does not match its sha256 in the manifest (modified or damaged)"
        )
        blocks: list[EpisodeBlock] = []
        episode_id = None
        try:
            _decode_into(data, path, blocks)
        except ShardError as exc:
            episode_id = exc.episode_id
            if episode_id is None and len(blocks) < len(shard.episodes):
                episode_id = shard.episodes[len(blocks)][0]
        decoded = [(b.episode_id, b.n_transitions) for b in blocks]
        changed = [listed[0] for got, listed in zip(decoded, shard.episodes, strict=False) if got != listed]
        if changed:
            episode_id = changed[0]
        where = f"; damage found in the block of episode {episode_id}" if episode_id is not None else ""
        return ShardError(f"{path}: shard {problem}{where}; reconvert it", path, episode_id)


def open_dataset(path: str | Path, allow_incomplete: bool = False) -> Dataset:
    """Open a dataset folder; an interrupted conversion is refused unless ``allow_incomplete``."""
    root = Path(path)
    manifest_path = root / MANIFEST_NAME
    if not manifest_path.is_file():
        raise ShardError(f"{root}: no {MANIFEST_NAME}; this is not a converted dataset folder", manifest_path)
    dataset = Dataset(root, _read_manifest(manifest_path))
    if not dataset.complete and not allow_incomplete:
        raise ShardError(
            f"{root}: the conversion did not finish; rerun it to complete the dataset", manifest_path
        )
    for shard in dataset.shards:
        if not (root / shard.file).is_file():
            raise ShardError(
                f"{root / shard.file}: shard listed in the manifest is missing", root / shard.file
            )
    listed = {shard.file for shard in dataset.shards}
    unlisted = sorted(p.name for p in root.glob("shard-*.msgpack") if p.name not in listed)
    if dataset.complete and unlisted:
        raise ShardError(
            f"{root}: {', '.join(unlisted)} on disk but not in the finished manifest; reconvert the dataset "
            "or move the stray shards away", manifest_path,
        )
    return dataset


def check_compatible(datasets: Sequence[Dataset]) -> None:
    """Refuse to mix datasets whose transitions mean different things (control mode, frame, points...)."""
    first = datasets[0]
    seen: dict[tuple[str, int], Path] = {(first.meta.source, e): first.root for e in first.episode_lengths}
    for other in datasets[1:]:
        for name in _COMPATIBILITY_FIELDS:
            mine, theirs = getattr(first.meta, name), getattr(other.meta, name)
            if mine != theirs:
                raise ShardError(
                    f"cannot combine {first.root} and {other.root}: {name} is {mine!r} vs "
                    f"{theirs!r}; convert both with the same settings",
                    other.root,
                )
        for episode_id in other.episode_lengths:
            key = (other.meta.source, episode_id)
            if key in seen:
                raise ShardError(
                    f"episode {episode_id} of source {other.meta.source!r} is in both {seen[key]} "
                    f"and {other.root}; the same demos were added twice",
                    other.root,
                    episode_id,
                )
            seen[key] = other.root
