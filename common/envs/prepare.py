"""``python -m common.envs.prepare``: build the ManiSkill2 CPU path into the project cache."""

from __future__ import annotations

import argparse
import sys

from common.cache import cache_root
from common.cli import run_cli
from common.envs import cpu_path, gpu_path
from common.policy import layer_norm_relu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m common.envs.prepare",
        description="Build the Vulkan shim layer, the CPU build of ManiSkill2's Warp and the policies' "
        "bf16 LayerNorm+ReLU CPU kernel into the project cache ($GP2E_CACHE_DIR, default ~/.cache/gp2e). "
        "deploy/setup.sh runs this.",
    )
    parser.add_argument("--force", action="store_true", help="rebuild even if the cache is up to date")
    parser.add_argument("--cuda", action="store_true",
                        help="also build ManiSkill2's Warp with CUDA for GPU nodes (needs a CUDA 12+ "
                        "toolkit: $CUDA_HOME, nvcc on PATH, or the cuda-build extra's wheels); no GPU needed")
    parser.add_argument("--cuda-archs", default=",".join(map(str, gpu_path.DEFAULT_ARCHS)),
                        help="SM versions to build for, comma-separated (80: A100, 89: L4/L40, 90: H100); "
                        "default %(default)s")
    parser.add_argument("--check-kernels", action="store_true",
                        help="implies --cuda: compile every soft-body kernel module through the build's "
                        "NVRTC for each architecture, as a GPU would at the first step (no GPU needed)")
    parser.add_argument("--where", action="store_true", help="only print the cache paths")
    args = parser.parse_args(argv)
    args.cuda = args.cuda or args.check_kernels
    archs = gpu_path.parse_archs(args.cuda_archs)
    if not args.where:
        cpu_path.prepare(force=args.force)
        try:
            layer_norm_relu.build_library(force=args.force)
        except layer_norm_relu.LayerNormReLUBuildError as error:
            print(f"LayerNorm+ReLU kernel not built, bf16 training on a CPU uses PyTorch's ops: {error}")
        if args.cuda:
            library = gpu_path.build_warp_cuda(archs, force=args.force)
            if args.check_kernels:
                compiled = gpu_path.check_kernels(library, archs, gpu_path.warp_cuda_dir(archs) / "ptx-check")
                modules = sorted({name for name, _ in compiled})
                print(f"NVRTC compiled {len(modules)} kernel modules for "
                      f"{', '.join(f'sm_{arch}' for arch in archs)}: {', '.join(modules)}")
    print(f"cache: {cache_root()}\nvulkan layer: {cpu_path.vulkan_layer_dir()}\n"
          f"warp cpu build: {cpu_path.warp_cpu_dir()}\n"
          f"LayerNorm+ReLU kernel: {layer_norm_relu.library_path()}")
    if args.cuda:
        print(f"warp cuda build: {gpu_path.warp_cuda_library(archs)}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
