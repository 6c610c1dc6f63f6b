"""ManiSkill2 0.5.3's bundled Warp on current NVIDIA GPUs, built with CUDA 12 or 13.

Stock mani-skill2 builds Warp's core library into site-packages the first time a soft-body env is made,
with the CUDA 11 toolchain in mind. What stops it on a current GPU node, and what this module does
instead (a patched copy of the native sources, built into the project cache; installed files untouched):

* ``cudaGraphInstantiate(&exec, graph, NULL, NULL, 0)`` is the pre-CUDA-12 signature and no longer
  compiles: ``cudaGraphInstantiateWithFlags(&exec, graph, 0)`` means the same since CUDA 11.4;
* its gencodes ``compute_52``/``compute_70`` are rejected by CUDA 13: SASS for the chosen architectures
  (default sm_80 and sm_90, the A100 and H100) plus PTX of the newest, for GPUs after it;
* it ``dlopen``s ``libcuda.so``, which driver-only containers lack: ``libcuda.so.1``;
* with more than one visible GPU it calls ``exit(1)``: it takes the first visible one (Ray pins each
  actor that asks for a GPU to its own through ``CUDA_VISIBLE_DEVICES``);
* the simulator's kernels are compiled at run time by NVRTC for the device's architecture, so the
  NVRTC linked here must know it (sm_90 needs CUDA 11.8 or later; both supported toolkits do);
* each generated kernel module also carries host launch functions (``<<<...>>>``), which NVRTC, compiling
  everything as device code, reads as device-side launches and rejects since CUDA 12. Warp launches
  NVRTC-built kernels by name through the driver API and never calls them: they are left out.

``check_kernels`` compiles every MPM kernel module for given architectures through that NVRTC path,
which needs no GPU: a CPU-only machine can tell that the GPU build compiles.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import re
import shutil
import subprocess
import tempfile
import types
from dataclasses import dataclass
from pathlib import Path

from common.cache import cache_root, run_build_step
from common.envs.errors import SETUP_COMMAND, EnvError
from common.envs.warp_bundle import (
    apply_source_patches,
    import_bundled_warp,
    installed_warp_dir,
    redirect_core_library,
    serialise_kernel_builds,
)

GPU_PATH_VERSION = "1"
DEFAULT_ARCHS = (80, 90)
NVRTC_DIR_FILE = "nvrtc-dir.txt"  # beside our warp.so: where the NVRTC it was linked against lives
CUDA_BUILD_EXTRA = 'pip install -c deploy/constraints.txt -e ".[cuda-build]"'

# (file under native/, text that must appear exactly once, replacement, why)
CUDA_PATCHES = (
    ("warp.cu", 'dlopen("libcuda.so", RTLD_NOW)', 'dlopen("libcuda.so.1", RTLD_NOW)',
     "driver-only containers have only the versioned name"),
    ("warp.cu", "cudaGraphInstantiate(&graph_exec, graph, NULL, NULL, 0)",
     "cudaGraphInstantiateWithFlags(&graph_exec, graph, 0)",
     "the five-argument form is gone since CUDA 12; the flags form means the same since CUDA 11.4"),
    ("warp.cu",
     "        if (count > 1) {\n"
     '          fprintf(stderr, "Found multiple visible CUDA devices. This is not supported. Please set the '
     'CUDA_VISIBLE_DEVICES environment variable before starting the process.");\n'
     "          exit(1);\n"
     "        }\n",
     "",
     "with several visible GPUs the first one is used (Ray pins actors that ask for a GPU)"),
)

class GpuPathError(EnvError):
    """The GPU build of ManiSkill2's Warp cannot be made or loaded; the message says what to install."""


@dataclass(frozen=True)
class CudaToolkit:
    root: Path
    version: str

    @property
    def nvcc(self) -> Path:
        return self.root / "bin" / "nvcc"

    @property
    def lib_dir(self) -> Path:
        return next((self.root / name for name in ("lib64", "lib") if (self.root / name).is_dir()),
                    self.root / "lib")

    @property
    def include_dir(self) -> Path:
        return self.root / "include"

    def nvrtc_library(self) -> Path:
        found = sorted(self.lib_dir.glob("libnvrtc.so.*[0-9]"), key=lambda path: len(path.name))
        found = [path for path in found if "builtins" not in path.name and ".alt." not in path.name]
        if not found:
            raise GpuPathError(f"no libnvrtc.so in {self.lib_dir}; install the CUDA toolkit's NVRTC "
                               f"({CUDA_BUILD_EXTRA})")
        return found[0]


def _nvcc_version(nvcc: Path) -> str:
    result = subprocess.run([str(nvcc), "--version"], capture_output=True, text=True)
    match = re.search(r"release (\d+\.\d+)", result.stdout)
    if result.returncode != 0 or match is None:
        raise GpuPathError(f"{nvcc} --version failed: {result.stderr.strip()[-500:]}")
    return match.group(1)


def _candidate_roots() -> list[Path]:
    """$CUDA_HOME, $CUDA_PATH, the nvcc on PATH, then NVIDIA's wheels (nvidia/cu13) in this environment."""
    roots = [Path(os.environ[name]) for name in ("CUDA_HOME", "CUDA_PATH") if os.environ.get(name)]
    on_path = shutil.which("nvcc")
    if on_path:
        roots.append(Path(on_path).resolve().parent.parent)
    spec = importlib.util.find_spec("nvidia")
    for location in (spec.submodule_search_locations or []) if spec else []:
        roots.extend(sorted(Path(location).glob("cu1[3-9]"), reverse=True))
    return roots


def find_cuda_toolkit() -> CudaToolkit:
    """The first CUDA toolkit (12 or later) with nvcc and the runtime's headers and static library."""
    seen = []
    for root in _candidate_roots():
        if not (root / "bin" / "nvcc").is_file() or root in seen:
            continue
        seen.append(root)
        version = _nvcc_version(root / "bin" / "nvcc")
        toolkit = CudaToolkit(root, version)
        if int(version.split(".")[0]) < 12:
            continue
        if (toolkit.include_dir / "cuda_runtime_api.h").is_file() and \
                (toolkit.lib_dir / "libcudart_static.a").is_file():
            return toolkit
    looked = ", ".join(str(root) for root in seen) or "none found"
    raise GpuPathError(f"no CUDA 12+ toolkit with nvcc, headers and libcudart_static ({looked}); set "
                       f"CUDA_HOME or install NVIDIA's compiler wheels: {CUDA_BUILD_EXTRA}")


def parse_archs(text: str) -> tuple[int, ...]:
    """``"80,90"`` -> ``(80, 90)``; each an SM version such as 80 (A100), 89 (L4/L40), 90 (H100)."""
    try:
        archs = tuple(sorted({int(part) for part in text.split(",") if part.strip()}))
    except ValueError:
        archs = ()
    if not archs or any(arch < 50 or arch > 150 for arch in archs):
        raise GpuPathError(f"CUDA architectures must be SM numbers like 80,90; got {text!r}")
    return archs


def gencode_flags(archs: tuple[int, ...]) -> list[str]:
    """Machine code for each architecture, and PTX of the newest so later GPUs can JIT it."""
    flags = [f"-gencode=arch=compute_{arch},code=sm_{arch}" for arch in archs]
    newest = max(archs)
    return [*flags, f"-gencode=arch=compute_{newest},code=compute_{newest}"]


def warp_cuda_dir(archs: tuple[int, ...]) -> Path:
    """Our CUDA build of Warp for these architectures; Warp's kernel cache lives here too."""
    return cache_root() / f"warp-cuda-v{GPU_PATH_VERSION}-sm{'_'.join(map(str, archs))}"


def warp_cuda_library(archs: tuple[int, ...]) -> Path:
    return warp_cuda_dir(archs) / "lib" / "warp.so"


def patch_cuda_sources(native_dir: Path) -> None:
    apply_source_patches(native_dir, CUDA_PATCHES, GpuPathError)


def build_warp_cuda(archs: tuple[int, ...] = DEFAULT_ARCHS, toolkit: CudaToolkit | None = None,
                    force: bool = False) -> Path:
    """Build Warp's core library with CUDA for ``archs`` from a patched copy of the installed sources."""
    library = warp_cuda_library(archs)
    if library.is_file() and not force:
        return library
    if shutil.which("g++") is None:
        raise GpuPathError(f"g++ is missing; run {SETUP_COMMAND}")
    toolkit = toolkit or find_cuda_toolkit()
    root = warp_cuda_dir(archs)
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=root, prefix=".build-"))
    try:
        native = staging / "native"
        shutil.copytree(installed_warp_dir() / "native", native)
        patch_cuda_sources(native)
        cu_object, cpp_object = staging / "warp.cu.o", staging / "warp.cpp.o"
        build = run_build_step
        build([str(toolkit.nvcc), "-O3", "--compiler-options", "-fPIC", *gencode_flags(archs),
               "--use_fast_math", "-DWP_CUDA", f"-I{native}", "-o", str(cu_object), "-c",
               str(native / "warp.cu")], GpuPathError)
        build(["g++", "-O3", "-DNDEBUG", "-DWP_CPU", "-DWP_DISABLE_CUDA=0", "-fPIC", "--std=c++14",
               f"-I{native}", "-c", str(native / "warp.cpp"), "-o", str(cpp_object)], GpuPathError)
        nvrtc = toolkit.nvrtc_library()
        partial = staging / "warp.so"
        build(["g++", "-shared", f"-Wl,-rpath,{nvrtc.parent}", "-o", str(partial), str(cpp_object),
               str(cu_object), f"-L{toolkit.lib_dir}", "-lcudart_static", f"-l:{nvrtc.name}", "-lpthread",
               "-ldl", "-lrt"], GpuPathError)
        library.parent.mkdir(parents=True, exist_ok=True)
        write_nvrtc_dir(library, nvrtc.parent)
        os.replace(partial, library)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return library


def write_nvrtc_dir(library: Path, nvrtc_dir: Path) -> None:
    (library.parent / NVRTC_DIR_FILE).write_text(str(nvrtc_dir))


def load_core(library: Path) -> ctypes.CDLL:
    """Load our CUDA build of Warp's core with the NVRTC it was linked against.

    NVRTC ``dlopen``s its builtins library by bare name, which the loader does not look for beside
    NVRTC itself; loaded first from the same folder, it is found by its name.
    """
    nvrtc_dir = Path((library.parent / NVRTC_DIR_FILE).read_text().strip())
    for builtins in sorted(nvrtc_dir.glob("libnvrtc-builtins.so.*")):
        if ".alt." not in builtins.name:
            ctypes.CDLL(str(builtins), mode=ctypes.RTLD_GLOBAL)
    return ctypes.CDLL(str(library))


def drop_host_launchers(codegen: types.ModuleType) -> None:
    """Generate CUDA modules without the ``<<<...>>>`` entry points that only a DLL build would use."""
    codegen.cuda_module_template = ""


def mpm_kernel_sources(warp: types.ModuleType) -> dict[str, str]:
    """CUDA source of every Warp module the six soft-body tasks define kernels in, as Warp generates it on
    a GPU (Warp's own rigid-body ``warp.sim`` modules are not used by them and are left out)."""
    from mani_skill2.envs.mpm import excavate_env, fill_env, hang_env, pinch_env, pour_env, write_env  # noqa: F401

    drop_host_launchers(warp.codegen)
    sources = {}
    for module in warp.context.user_modules.values():
        if module.kernels and not module.name.startswith("warp.sim."):
            source = warp.context.ModuleBuilder(module, module.options).codegen_cuda()
            if source not in sources.values():
                sources[module.name] = source
    return sources


def check_kernels(library: Path, archs: tuple[int, ...], out_dir: Path) -> dict[tuple[str, int], Path]:
    """Compile every MPM kernel module with the NVRTC inside ``library`` for each of ``archs``.

    This is the call Warp makes on a GPU at the first step of an env; here it runs without one. Returns
    the PTX written per (module, arch); raises on the first module that does not compile.
    """
    warp = import_bundled_warp()
    core = load_core(library)
    core.cuda_compile_program.restype = ctypes.c_size_t
    core.cuda_compile_program.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_bool,
                                          ctypes.c_bool, ctypes.c_bool, ctypes.c_char_p]
    include_dir = str(installed_warp_dir() / "native").encode()
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {}
    for name, source in sorted(mpm_kernel_sources(warp).items()):
        for arch in archs:
            ptx = out_dir / f"{name}_sm{arch}.ptx"
            error = core.cuda_compile_program(source.encode(), arch, include_dir, False, False, False,
                                              str(ptx).encode())
            if error or not ptx.is_file():
                raise GpuPathError(f"NVRTC could not compile Warp module {name} for sm_{arch}")
            written[(name, arch)] = ptx
    return written


def device_arch() -> int:
    """The SM version of the first visible GPU."""
    import torch

    if not torch.cuda.is_available():
        raise GpuPathError("no CUDA device visible to torch; the GPU path needs a CUDA build of torch "
                           "and a GPU (or use sim_device='cpu')")
    major, minor = torch.cuda.get_device_capability(0)
    return 10 * major + minor


def build_runs_on(archs: tuple[int, ...], device: int) -> str | None:
    """How a build for ``archs`` runs on a GPU of SM version ``device``: "machine code" of the same major
    version and no newer minor (sm_80 code runs on the sm_86 A10G), "ptx" of the newest architecture
    compiled by the driver for a newer GPU, or None."""
    if any(arch // 10 == device // 10 and arch <= device for arch in archs):
        return "machine code"
    return "ptx" if max(archs) <= device else None


def cached_build_for(device: int) -> Path | None:
    """A build in the cache that runs on ``device``, machine code preferred over PTX."""
    builds = {}
    for library in cache_root().glob(f"warp-cuda-v{GPU_PATH_VERSION}-sm*/lib/warp.so"):
        archs = tuple(int(arch) for arch in library.parent.parent.name.rsplit("-sm", 1)[1].split("_"))
        builds.setdefault(build_runs_on(archs, device), library)
    return builds.get("machine code") or builds.get("ptx")


def activate_cuda() -> None:
    """Make this process's soft-body envs use our CUDA build of Warp instead of building the stock one.

    Uses a cached build that runs on the device (the image's sm_80/sm_90 one covers A100, A10G, L4, H100);
    otherwise builds one for the device into the cache (a CUDA toolkit is then needed on the node).
    """
    arch = device_arch()
    library = cached_build_for(arch) or build_warp_cuda((arch,))
    warp = import_bundled_warp()
    warp.config.kernel_cache_dir = str(library.parent.parent)
    redirect_core_library(warp, library, before_load=lambda: load_core(library))
    drop_host_launchers(warp.codegen)
    serialise_kernel_builds(warp.context.Module, library.parent.parent)
    from mani_skill2.envs.mpm import base_env

    base_env.dll = str(library)
