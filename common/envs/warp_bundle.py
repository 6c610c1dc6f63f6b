"""ManiSkill2's bundled Warp fork (``warp_maniskill``), as both simulator paths load and build it.

The CPU path (``cpu_path``) and the CUDA path (``gpu_path``) each compile their own core library from a
patched copy of the fork's native sources and make Warp load it; what they share is here: where the
installed sources are, the source patches, the import, the core-library redirect and the lock that lets
one process at a time build a kernel module into the shared cache.
"""

from __future__ import annotations

import fcntl
import sys
import types
from pathlib import Path

from common.envs.errors import SETUP_COMMAND, EnvError


def installed_warp_dir() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("warp_maniskill")
    if spec is None or spec.origin is None:
        raise EnvError(f"mani-skill2 0.5.3 (warp_maniskill) is not installed; run {SETUP_COMMAND}")
    return Path(spec.origin).parent / "warp"


def apply_source_patches(native_dir: Path, patches, error: type[EnvError]) -> None:
    """Apply (file, text found exactly once, replacement, why) patches to a copy of Warp's native dir."""
    for name, old, new, _why in patches:
        path = native_dir / name
        text = path.read_text()
        if text.count(old) != 1:
            raise error(
                f"{name} does not look like mani-skill2 0.5.3's warp sources (patch anchor not found once); "
                "reinstall mani-skill2==0.5.3"
            )
        path.write_text(text.replace(old, new))


def import_bundled_warp() -> types.ModuleType:
    """Import ManiSkill2's Warp fork the way ManiSkill2 does (as the top-level ``warp``)."""
    warp_root = str(installed_warp_dir().parent)
    if warp_root not in sys.path:
        sys.path.append(warp_root)
    import warp
    import warp.build
    import warp.codegen
    import warp.config

    if getattr(warp.config, "version", None) != "0.3.1":
        raise EnvError("the imported 'warp' is not ManiSkill2's bundled fork 0.3.1; "
                           "uninstall warp-lang from this environment")
    return warp


def serialise_kernel_builds(module_class: type, cache_dir: Path) -> None:
    """Let one process at a time build a kernel module into the shared cache.

    Warp writes a module's generated source, object file and hash under fixed names, so env actors that
    start together on a fresh machine could compile from, or load, each other's half-written files. Under
    a file lock the later process finds the finished build by its hash and loads it.
    """
    if getattr(module_class.load, "serialised", False):
        return
    load = module_class.load
    lock_path = cache_dir / ".kernel-build.lock"

    def load_locked(module, device):
        if module.dll if device == "cpu" else module.cuda:
            return True
        with open(lock_path, "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            return load(module, device)

    load_locked.serialised = True
    module_class.load = load_locked


def redirect_core_library(warp: types.ModuleType, library: Path, before_load=None) -> None:
    """Make Warp load ``library`` where it looks for the core it would have built into site-packages;
    ``before_load()``, if given, runs first (the CUDA build preloads its NVRTC builtins)."""
    load_dll = warp.build.load_dll

    def load_our_core(dll_path):
        if Path(dll_path).name == "warp.so" and Path(dll_path).parent.name == "bin":
            if before_load is not None:
                before_load()
            return load_dll(str(library))
        return load_dll(dll_path)

    warp.build.load_dll = load_our_core
