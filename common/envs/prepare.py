"""``python -m common.envs.prepare``: build the ManiSkill2 CPU path into the project cache."""

from __future__ import annotations

import argparse
import sys

from common.cli import run_cli
from common.envs import cpu_path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m common.envs.prepare",
        description="Build the Vulkan shim layer and the CPU build of ManiSkill2's Warp into the project "
        "cache ($GP2E_CACHE_DIR, default ~/.cache/gp2e). deploy/setup.sh runs this.",
    )
    parser.add_argument("--force", action="store_true", help="rebuild even if the cache is up to date")
    parser.add_argument("--where", action="store_true", help="only print the cache paths")
    args = parser.parse_args(argv)
    if not args.where:
        cpu_path.prepare(force=args.force)
    print(f"cache: {cpu_path.cache_root()}\nvulkan layer: {cpu_path.vulkan_layer_dir()}\n"
          f"warp cpu build: {cpu_path.warp_cpu_dir()}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
