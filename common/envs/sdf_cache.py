"""The SDF volumes of a soft-body task's rigid bodies, kept in our cache as npz on either device.

ManiSkill2 builds them once per task (minutes for Hang-v0) and keeps them as a pickle beside its own
sources; ``redirect_sdf_cache`` keeps them in the project cache instead, read without pickle, built in
process, one process at a time.
"""

from __future__ import annotations

import fcntl
import functools
import io
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from common.atomic import write_atomically
from common.cache import cache_root


def sdf_cache_dir() -> Path:
    return cache_root() / "sdf"


class _InProcessPool:
    """Stands in for ``multiprocessing.Pool`` while ManiSkill2 builds an SDF cache: its ``Pool(8)``
    forks the env actor's process, and a fork of a Ray worker (its threads, its SIGTERM handler) hung
    there for an hour in CI. The build runs once per machine and task, on a few meshes."""

    def __init__(self, *_args, **_kwargs):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *_exc):
        return False

    def imap(self, function, items):
        return map(function, items)


def sdf_cache_file(env_class_name: str) -> Path:
    """A task's SDF volumes, kept as npz (arrays only, read without pickle)."""
    return sdf_cache_dir() / f"{env_class_name}.sdf.npz"


def save_sdf_cache(path: Path, signature: bytes, sdfs: list) -> None:
    """Write ``sdfs`` (per coupled actor: None or ManiSkill2's dict of arrays) in one atomic step."""
    arrays = {"signature": np.frombuffer(signature, dtype=np.uint8), "count": np.array(len(sdfs))}
    for index, volume in enumerate(sdfs):
        for name, value in (volume or {}).items():
            arrays[f"{index}.{name}"] = np.asarray(value)
            if arrays[f"{index}.{name}"].dtype == object:  # npz would pickle it, and we read without
                raise ValueError(f"SDF volume {index}'s {name!r} is not a plain array")
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    write_atomically(path, buffer.getvalue())


def load_sdf_cache(path: Path) -> tuple[bytes, list] | None:
    """(signature, sdfs) as ``save_sdf_cache`` wrote them; None, with a note, for a file it cannot read."""
    try:
        with np.load(path, allow_pickle=False) as stored:
            sdfs: list[dict | None] = [None] * int(stored["count"])
            for key in stored.files:
                index, _, name = key.partition(".")
                if name:
                    sdfs[int(index)] = {**(sdfs[int(index)] or {}), name: stored[key]}
            return stored["signature"].tobytes(), sdfs
    except Exception as exc:  # noqa: BLE001 - a damaged archive fails in many ways; each means rebuild
        print(f"[gp2e] {path.name} cannot be read ({type(exc).__name__}: {exc}): building it again",
              file=sys.stderr, flush=True)
        return None


def redirect_sdf_cache() -> None:
    """ManiSkill2 keeps its SDF cache next to its own sources as a pickle, which it reads back on every
    start. Keep the volumes in our cache as npz instead: ManiSkill2 gets them in a pickle we write from
    the npz into a private temporary folder (and reads nothing else), and one it builds there, in this
    process, is saved back as npz. Build it without forking, and let one process at a time build or
    read it, so that env actors starting together on a fresh machine build it once."""
    import multiprocessing
    import pickle

    from mani_skill2.envs.mpm.base_env import MPMBaseEnv

    if isinstance(MPMBaseEnv.__dict__.get("sdf_cache"), property):
        return
    setup_bodies = MPMBaseEnv._setup_mpm_bodies

    @functools.wraps(setup_bodies)
    def setup_bodies_unforked(env):
        directory = sdf_cache_dir()
        directory.mkdir(parents=True, exist_ok=True)
        kept = sdf_cache_file(type(env).__name__)
        forking_pool = multiprocessing.Pool
        with open(directory / ".sdf-build.lock", "a") as lock, \
                tempfile.TemporaryDirectory(prefix="gp2e-sdf-") as private:
            fcntl.flock(lock, fcntl.LOCK_EX)
            handed = Path(private) / "cache.sdf"
            stored = load_sdf_cache(kept) if kept.is_file() else None
            if stored is not None:
                with open(handed, "wb") as handle:
                    pickle.dump({"signature": stored[0], "sdfs": stored[1]}, handle)
            before = _file_stamp(handed)
            env._gp2e_sdf_pickle = str(handed)
            multiprocessing.Pool = _InProcessPool
            try:
                return setup_bodies(env)
            finally:
                multiprocessing.Pool = forking_pool
                del env._gp2e_sdf_pickle
                if _file_stamp(handed) != before:  # ManiSkill2 built the volumes and wrote them there
                    _keep_built_sdf_cache(handed, kept)

    MPMBaseEnv.sdf_cache = property(lambda env: getattr(env, "_gp2e_sdf_pickle", os.devnull),
                                    lambda env, _ignored: None)
    MPMBaseEnv._setup_mpm_bodies = setup_bodies_unforked


def _keep_built_sdf_cache(handed: Path, kept: Path) -> None:
    """Save the volumes ManiSkill2 built into ``handed`` as our npz; a failure costs the next start a
    rebuild, not this start."""
    import pickle

    try:
        with open(handed, "rb") as handle:
            built = pickle.load(handle)  # written by this process a moment ago, in a 0700 folder
        save_sdf_cache(kept, built["signature"], built["sdfs"])
    except Exception as exc:  # noqa: BLE001 - a write cut short by an error fails in many ways
        print(f"[gp2e] could not keep the SDF cache in {kept} ({type(exc).__name__}: {exc}): the next "
              "start builds it again", file=sys.stderr, flush=True)


def _file_stamp(path: Path) -> tuple[int, int] | None:
    if not path.is_file():
        return None
    status = path.stat()
    return status.st_size, status.st_mtime_ns
