"""Run ManiSkill2 0.5.3's soft-body (MPM) tasks on a machine without a GPU.

ManiSkill2 writes its MPM code for CUDA only. This module removes each obstacle without editing the
installed packages (see ``shared/spec/maniskill2-cpu.md`` for the measurements behind each step):

* rendering: SAPIEN 2 runs on Mesa's lavapipe once a small Vulkan layer of ours (``native/``) fakes the
  ``VK_KHR_external_semaphore_fd`` extension it insists on;
* physics: a CPU-only build of ManiSkill2's bundled Warp 0.3.1 fork (``warp_maniskill``), compiled into
  our cache from a patched copy of its native sources: stubs for two device-only symbols and the fix
  of a real bug in the CPU trilinear SDF interpolation;
* Python side, patched at run time: kernel cache and core library in our cache, kernels compiled as
  inlined functions (2.7x faster), the ``alloc_host`` ctypes fix, ManiSkill2's hard-coded ``"cuda"``
  sent to the CPU, particles uploaded to the renderer through SAPIEN's attribute API instead of a
  CUDA-Vulkan shared buffer, Pinch's CUDA-only Chamfer distance replaced by a KD-tree, and the MPM
  grid kernels launched only over the cells the particles reach (``mpm_grid``, through a launch list
  our kernel templates add).

``common.envs.sim_device.activate`` chooses between this path and the CUDA one (``gpu_path``); the Warp
plumbing both share is in ``warp_bundle``, the SDF cache both use in ``sdf_cache``.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import types
from pathlib import Path

import numpy as np

from common.cache import cache_root, run_build_step
from common.envs.errors import SETUP_COMMAND, EnvError
from common.envs.kernel_flags import PORTABLE_FLAGS, kernel_compile_flags
from common.envs.warp_bundle import (
    apply_source_patches,
    import_bundled_warp,
    installed_warp_dir,
    redirect_core_library,
    serialise_kernel_builds,
)

CPU_PATH_VERSION = "1"
SHIM_LAYER_NAME = "VK_LAYER_GP2E_external_semaphore_shim"
SHIM_SOURCE = Path(__file__).parent / "native" / "external_semaphore_shim.c"


class CpuPathError(EnvError):
    """The CPU path cannot run on this machine; the message says which setup step fixes it."""


def vulkan_layer_dir() -> Path:
    return cache_root() / "vulkan-layer"


def warp_cpu_dir() -> Path:
    """Root of our Warp CPU build; Warp's kernel cache lives here too, next to the patched headers."""
    return cache_root() / f"warp-cpu-v{CPU_PATH_VERSION}"


def warp_core_library() -> Path:
    return warp_cpu_dir() / "lib" / "warp.so"


def _publish_dir(staging: Path, target: Path) -> None:
    """Replace ``target`` by the finished ``staging`` dir so readers never see a half-built one."""
    if target.exists():
        shutil.rmtree(target)
    os.replace(staging, target)


def build_vulkan_layer(force: bool = False) -> Path:
    """Compile the extension shim layer and write its loader manifest; returns the layer dir."""
    target = vulkan_layer_dir()
    source_digest = hashlib.sha256(SHIM_SOURCE.read_bytes()).hexdigest()[:16]
    stamp = target / "source.sha256"
    if not force and stamp.is_file() and stamp.read_text() == source_digest:
        return target
    if shutil.which("gcc") is None:
        raise CpuPathError(f"gcc is missing; run {SETUP_COMMAND}")
    if not Path("/usr/include/vulkan/vk_layer.h").is_file():
        raise CpuPathError(f"Vulkan headers (libvulkan-dev) are missing; run {SETUP_COMMAND}")
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=target.parent, prefix=".vulkan-layer-"))
    library = staging / "libgp2e_external_semaphore_shim.so"
    run_build_step(["gcc", "-O2", "-shared", "-fPIC", "-fvisibility=hidden", "-Wl,-Bsymbolic",
                    "-o", str(library), str(SHIM_SOURCE)], CpuPathError)
    manifest = (
        "{\n"
        '  "file_format_version": "1.1.2",\n'
        '  "layer": {\n'
        f'    "name": "{SHIM_LAYER_NAME}",\n'
        '    "type": "GLOBAL",\n'
        f'    "library_path": "./{library.name}",\n'
        '    "api_version": "1.3.0",\n'
        '    "implementation_version": "1",\n'
        '    "description": "Advertises VK_KHR_external_semaphore_fd so SAPIEN 2 accepts lavapipe"\n'
        "  }\n"
        "}\n"
    )
    (staging / f"{SHIM_LAYER_NAME}.json").write_text(manifest)
    (staging / "source.sha256").write_text(source_digest)
    staging.chmod(0o755)
    _publish_dir(staging, target)
    return target


# (file under native/, text that must appear exactly once, replacement, why)
NATIVE_SOURCE_PATCHES = [
    (
        "dense_volume.h",
        "return c0 * (1 - frac_w) + c1 * (1 - frac_w);",
        "return c0 * (1 - frac_w) + c1 * frac_w;",
        "trilinear interpolation weighted both z-slices by (1 - w); the GPU path uses texture hardware",
    ),
    (
        "warp.cpp",
        "#endif // WP_DISABLE_CUDA",
        "uint64_t dense_volume_create_device(float*, uint64_t, uint64_t, uint64_t, int, const wp::vec3*,\n"
        "                                    const wp::quat*, const wp::vec3*) { return 0; }\n"
        "void dense_volume_destroy_device(uint64_t) {}\n"
        "#endif // WP_DISABLE_CUDA",
        "the CPU-only build lacks two device symbols that the Python side binds at load time",
    ),
]

def _patch_native_sources(native_dir: Path) -> None:
    apply_source_patches(native_dir, NATIVE_SOURCE_PATCHES, CpuPathError)


def build_warp_cpu(force: bool = False) -> Path:
    """Build the CPU-only Warp core library from a patched copy of the installed native sources."""
    library = warp_core_library()
    if library.is_file() and not force:
        return library
    if shutil.which("g++") is None:
        raise CpuPathError(f"g++ is missing; run {SETUP_COMMAND}")
    root = warp_cpu_dir()
    root.mkdir(parents=True, exist_ok=True)
    staging_native = Path(tempfile.mkdtemp(dir=root, prefix=".native-"))
    shutil.rmtree(staging_native)
    shutil.copytree(installed_warp_dir() / "native", staging_native)
    _patch_native_sources(staging_native)
    object_file = staging_native / "warp.cpp.o"
    run_build_step(["g++", *PORTABLE_FLAGS, f"-I{staging_native}", "-c",
                    str(staging_native / "warp.cpp"), "-o", str(object_file)], CpuPathError)
    staging_lib = root / ".warp.so.partial"
    run_build_step(["g++", "-shared", "-o", str(staging_lib), str(object_file)], CpuPathError)
    object_file.unlink()
    _publish_dir(staging_native, root / "native")
    library.parent.mkdir(parents=True, exist_ok=True)
    os.replace(staging_lib, library)
    return library


def prepare(force: bool = False) -> None:
    """Build everything the CPU path needs into the project cache (setup runs this once)."""
    build_vulkan_layer(force=force)
    build_warp_cpu(force=force)


def configure_rendering() -> None:
    """Point Vulkan at our shim layer and the shader cache (SAPIEN reads these when it starts)."""
    layer_dir = vulkan_layer_dir()
    if not (layer_dir / f"{SHIM_LAYER_NAME}.json").is_file():
        raise CpuPathError(f"the Vulkan shim layer is not built; run {SETUP_COMMAND}")
    existing = [p for p in os.environ.get("VK_LAYER_PATH", "").split(os.pathsep) if p]
    if str(layer_dir) not in existing:
        os.environ["VK_LAYER_PATH"] = os.pathsep.join([str(layer_dir), *existing])
    layers = [name for name in os.environ.get("VK_INSTANCE_LAYERS", "").split(os.pathsep) if name]
    if SHIM_LAYER_NAME not in layers:
        os.environ["VK_INSTANCE_LAYERS"] = os.pathsep.join([*layers, SHIM_LAYER_NAME])
    shader_cache = cache_root() / "mesa-shaders"
    shader_cache.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("MESA_SHADER_CACHE_DIR", str(shader_cache))
    os.environ.setdefault("MESA_SHADER_CACHE_MAX_SIZE", "1G")


_VULKAN_PROBE = """
import sapien.core as sapien
engine = sapien.Engine()
renderer = sapien.SapienRenderer(offscreen_only=True)
engine.set_renderer(renderer)
scene = engine.create_scene()
scene.set_ambient_light([0.5, 0.5, 0.5])
builder = scene.create_actor_builder()
builder.add_box_visual(half_size=[0.1, 0.1, 0.1])
builder.build_kinematic()
camera = scene.add_camera("probe", 8, 8, 1.0, 0.01, 10)
camera.set_pose(sapien.Pose([-1, 0, 0]))
scene.update_render()
camera.take_picture()
print("VULKAN_OK")
"""
ICD_DIRS = (Path("/usr/share/vulkan/icd.d"), Path("/etc/vulkan/icd.d"))
_vulkan_checked = False


def _vulkan_setup_key() -> str:
    """Fingerprint of what decides whether rendering works: Vulkan variables, drivers, SAPIEN."""
    from importlib.metadata import version

    import sapien.core  # noqa: F401  (fills in VK_ICD_FILENAMES when unset, as it will for the envs)

    parts = [f"{key}={os.environ[key]}" for key in sorted(os.environ) if key.startswith("VK_")]
    for directory in ICD_DIRS:
        for icd in sorted(directory.glob("*.json")):
            parts.append(f"{icd}:{icd.stat().st_mtime_ns}")
    parts.append(f"sapien={version('sapien')}")
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def check_vulkan() -> None:
    """Render one tiny image in a child process; SAPIEN crashes the process outright without Vulkan.

    A success is remembered in the cache for the same drivers and Vulkan settings, since the probe
    costs several seconds and every env actor would pay it.
    """
    global _vulkan_checked
    if _vulkan_checked:
        return
    stamp = cache_root() / "vulkan-ok"
    key = _vulkan_setup_key()
    if stamp.is_file() and stamp.read_text() == key:
        _vulkan_checked = True
        return
    result = subprocess.run([sys.executable, "-W", "ignore", "-c", _VULKAN_PROBE], capture_output=True,
                            text=True, timeout=300)
    if "VULKAN_OK" not in result.stdout:
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        detail = lines[-1].strip() if lines else f"renderer probe exited with code {result.returncode}"
        raise EnvError(f"no usable Vulkan device for SAPIEN ({detail}); run {SETUP_COMMAND}")
    stamp.parent.mkdir(parents=True, exist_ok=True)
    partial = stamp.with_suffix(f".{os.getpid()}.partial")
    partial.write_text(key)
    os.replace(partial, stamp)
    _vulkan_checked = True


def _compile_kernel_module(cpp_path, cu_path, dll_path, config="release", verify_fp=False, force=False):
    """Replacement for warp.build.build_dll: compile a generated CPU kernel module against our headers."""
    native_dir = warp_cpu_dir() / "native"
    flags = list(kernel_compile_flags())
    if verify_fp:
        flags.append("-DWP_VERIFY_FP")
    object_file = f"{cpp_path}.o"
    run_build_step(["g++", *flags, f"-I{native_dir}", "-c", str(cpp_path), "-o", object_file], CpuPathError)
    partial = f"{dll_path}.partial"
    run_build_step(["g++", "-shared", "-o", partial, object_file], CpuPathError)
    os.replace(partial, dll_path)


INLINE = "static inline __attribute__((always_inline))"


def _inline_cpu_templates(codegen: types.ModuleType) -> None:
    """Let the compiler fuse each kernel body into its launch loop (Fill: 11 s -> 2.1 s per step)."""
    if INLINE in codegen.cpu_kernel_template:
        return
    codegen.cpu_function_template = codegen.cpu_function_template.replace(
        "static {return_type} {name}(", f"{INLINE} {{return_type}} {{name}}("
    ).replace("static void adj_{name}(", f"{INLINE} void adj_{{name}}(")
    codegen.cpu_kernel_template = codegen.cpu_kernel_template.replace(
        "void {name}_cpu_kernel_forward(", f"{INLINE} void {{name}}_cpu_kernel_forward("
    ).replace("void {name}_cpu_kernel_backward(", f"{INLINE} void {{name}}_cpu_kernel_backward(")


LAUNCH_LIST_HEADER = """
// gp2e: while a launch list is set, a forward launch runs only its thread indices, in its order
static const int* gp2e_launch_tids = nullptr;
static int gp2e_launch_tid_count = 0;

extern "C" WP_API void gp2e_set_launch_tids(const int* tids, int count)
{
    gp2e_launch_tids = tids;
    gp2e_launch_tid_count = count;
}
"""
FULL_FORWARD_LOOP = """    set_launch_bounds(dim);

    for (int i=0; i < dim.size; ++i)
    {{
        s_threadIdx = i;

        {name}_cpu_kernel_forward({forward_params});
    }}"""
LISTED_FORWARD_LOOP = FULL_FORWARD_LOOP.replace("""    set_launch_bounds(dim);
""", """    set_launch_bounds(dim);

    if (gp2e_launch_tids)
    {{
        for (int k=0; k < gp2e_launch_tid_count; ++k)
        {{
            s_threadIdx = gp2e_launch_tids[k];

            {name}_cpu_kernel_forward({forward_params});
        }}
        return;
    }}
""")


def _launch_list_templates(codegen: types.ModuleType) -> None:
    """Give every CPU kernel module a launch list (``mpm_grid`` runs the grid kernels over the occupied
    cells with it)."""
    if "gp2e_launch_tids" in codegen.cpu_module_header:
        return
    if FULL_FORWARD_LOOP not in codegen.cpu_module_template:
        raise CpuPathError("ManiSkill2's Warp generates CPU launches unlike 0.3.1's; reinstall mani-skill2 "
                           f"0.5.3 ({SETUP_COMMAND})")
    codegen.cpu_module_header += LAUNCH_LIST_HEADER
    codegen.cpu_module_template = codegen.cpu_module_template.replace(FULL_FORWARD_LOOP, LISTED_FORWARD_LOOP)


def kernel_cache_dir(codegen: types.ModuleType) -> Path:
    """Where kernel modules built from the current templates and compiler flags live: Warp's cache hash
    covers the kernels' Python source only, so a change of our templates or flags must not find modules
    built from the old ones."""
    templates = (codegen.cpu_module_header, codegen.cpu_module_template, codegen.cpu_kernel_template,
                 codegen.cpu_function_template, *kernel_compile_flags())
    digest = hashlib.sha256("\0".join(templates).encode()).hexdigest()[:16]
    return warp_cpu_dir() / f"kernels-{digest}"


def _patch_warp(warp: types.ModuleType) -> None:
    library = warp_core_library()
    if not library.is_file():
        raise CpuPathError(f"ManiSkill2's Warp has no CPU build here yet; run {SETUP_COMMAND}")
    _inline_cpu_templates(warp.codegen)
    _launch_list_templates(warp.codegen)
    kernels = kernel_cache_dir(warp.codegen)
    kernels.mkdir(parents=True, exist_ok=True)
    warp.config.kernel_cache_dir = str(kernels)
    redirect_core_library(warp, library)
    warp.build.build_dll = _compile_kernel_module
    serialise_kernel_builds(warp.context.Module, kernels)
    warp.init()
    runtime = warp.context.runtime
    core_alloc_host = runtime.core.alloc_host
    runtime.host_allocator.alloc_func = lambda num_bytes: core_alloc_host(ctypes.c_size_t(int(num_bytes)))


class _WarpOnDevice(types.ModuleType):
    """Stands in for ``warp`` inside ManiSkill2's MPM modules and sends their hard-coded "cuda" elsewhere."""

    _DEVICE_FUNCTIONS = ("array", "empty", "zeros", "launch", "from_numpy", "empty_like", "zeros_like",
                         "clone")

    def __init__(self, warp: types.ModuleType, device: str):
        super().__init__(warp.__name__)
        self._warp = warp
        self._device = device
        for name in self._DEVICE_FUNCTIONS:
            setattr(self, name, self._redirected(getattr(warp, name)))

    def _redirected(self, function):
        def call(*args, **kwargs):
            if kwargs.get("device") == "cuda":
                kwargs["device"] = self._device
            return function(*args, **kwargs)

        call.__doc__ = function.__doc__
        return call

    def __getattr__(self, name):
        return getattr(self._warp, name)


def _chamfer_distance_kdtree(xyz1, n1, xyz2, n2, dist1, dist2, index1, index2):
    """CPU twin of warp.distance.compute_chamfer_distance: squared nearest distances both ways."""
    from scipy.spatial import cKDTree

    points1 = xyz1.numpy()[:n1]
    points2 = xyz2.numpy()[:n2]
    d12, i12 = cKDTree(points2).query(points1)
    d21, i21 = cKDTree(points1).query(points2)
    dist1.numpy()[:n1] = (d12**2).astype(np.float32)
    dist2.numpy()[:n2] = (d21**2).astype(np.float32)
    index1.numpy()[:n1] = i12
    index2.numpy()[:n2] = i21


def _patch_mpm_envs(warp: types.ModuleType) -> None:
    from mani_skill2.envs.mpm import (
        base_env,
        excavate_env,
        fill_env,
        hang_env,
        pinch_env,
        pour_env,
        write_env,
    )
    from warp_maniskill.mpm import mpm_simulator
    from warp_maniskill.mpm.mpm_model import MPMModelBuilder
    from warp_maniskill.mpm.mpm_simulator import Simulator

    from common.envs.contact_kernels import list_live_pairs
    from common.envs.fast_launch import PackedLaunch
    from common.envs.mpm_contacts import ContactTrimmedLaunch
    from common.envs.mpm_grid import GridTrimmedLaunch

    off = speedups_off()
    packed = PackedLaunch(warp)
    contacts = ContactTrimmedLaunch(packed, warp, list_live_pairs)
    grid = GridTrimmedLaunch(contacts)
    packed.enabled, contacts.enabled, grid.enabled = ("launch" not in off, "contacts" not in off,
                                                      "grid" not in off)

    class CpuSimulator(Simulator):
        def __init__(self, device="cpu"):
            super().__init__(device="cpu")

        def simulate(self, model, state_in, state_out, dt):
            contacts.particle_radius = float(model.struct.particle_radius)
            super().simulate(model, state_in, state_out, dt)

    class CpuModelBuilder(MPMModelBuilder):
        def finalize(self, device="cpu"):
            return super().finalize("cpu")

    warp_on_cpu = _WarpOnDevice(warp, "cpu")
    for module in (base_env, excavate_env, fill_env, hang_env, pinch_env, pour_env, write_env):
        if hasattr(module, "wp"):
            module.wp = warp_on_cpu
        if hasattr(module, "MPMSimulator"):
            module.MPMSimulator = CpuSimulator
        if hasattr(module, "MPMModelBuilder"):
            module.MPMModelBuilder = CpuModelBuilder
    _replace_launch(mpm_simulator, warp, grid)
    base_env.dll = str(warp_core_library())
    pinch_env.compute_chamfer_distance = _chamfer_distance_kdtree

    env_class = base_env.MPMBaseEnv
    env_class._setup_render_particles = _setup_render_particles_cpu
    env_class._initialize_render_particles = _initialize_render_particles_cpu
    env_class.update_render = _update_render_cpu
    env_class.copy_array_to_numpy = _copy_array_to_numpy_cpu
    if "sync" not in off:
        env_class.sync_actors = _sync_actors_cpu


SPEEDUPS_OFF_VARIABLE = "GP2E_CPU_PATH_OFF"
SPEEDUPS = ("grid", "contacts", "launch", "sync")
"""The run-time speedups of the CPU path, each bit for bit ManiSkill2's own step: grid kernels over the
reached cells (``mpm_grid``), contacts for the pairs that can touch (``mpm_contacts``), launches
without Warp's Python cost (``fast_launch``), body poses written into the MPM states in place."""


def speedups_off() -> frozenset[str]:
    """The speedups ``GP2E_CPU_PATH_OFF`` (comma-separated) turns off, for benchmarks and checks."""
    named = frozenset(name.strip() for name in os.environ.get(SPEEDUPS_OFF_VARIABLE, "").split(",")
                      if name.strip())
    unknown = sorted(named - set(SPEEDUPS))
    if unknown:
        raise CpuPathError(f"{SPEEDUPS_OFF_VARIABLE} names {', '.join(unknown)}; the CPU path's speedups are "
                           f"{', '.join(SPEEDUPS)}")
    return named


def _sync_actors_cpu(self):
    """ManiSkill2's ``sync_actors`` writing the coupled bodies' poses and velocities into every MPM
    state's arrays in place, where ManiSkill2 builds two temporary Warp arrays per state."""
    if not self._coupled_actors:
        return
    body_q = np.empty((len(self._coupled_actors), 7), dtype=np.float32)
    body_qd = np.empty((len(self._coupled_actors), 6), dtype=np.float32)
    for index, actor in enumerate(self._coupled_actors):
        pose = actor.pose
        body_q[index, :3] = pose.p
        body_q[index, 3:6] = pose.q[1:]  # SAPIEN's (w, x, y, z) as Warp's (x, y, z, w)
        body_q[index, 6] = pose.q[0]
        body_qd[index, :3] = actor.angular_velocity
        body_qd[index, 3:] = actor.velocity
    for state in self.mpm_states:
        state.body_q.numpy()[:] = body_q
        state.body_qd.numpy()[:] = body_qd


def _replace_launch(simulator_module: types.ModuleType, warp: types.ModuleType, launch) -> None:
    """Give ``simulator_module`` (warp_maniskill's ``mpm_simulator``) a ``wp`` launching with ``launch``."""
    standin = types.ModuleType(warp.__name__)
    standin.__dict__.update(warp.__dict__)
    standin.launch = launch
    simulator_module.wp = standin


def _setup_render_particles_cpu(self):
    """Create the particle render body; on the CPU its buffers are filled through SAPIEN attributes."""
    capacity = self.mpm_model.max_n_particles
    self.pcd = self._scene.add_particle_entity(np.zeros((capacity, 3), dtype=np.float32))
    self._render_colors = np.zeros((capacity, 4), dtype=np.float32)
    self._render_colors[:, :3] = self.mpm_model.mpm_particle_colors
    self._render_positions = np.zeros((capacity, 3), dtype=np.float32)
    self.pcd.visual_body.set_attribute("color", self._render_colors)
    self.pcd.visual_body.set_attribute("scale", np.full(capacity, 0.005, dtype=np.float32))
    self.vertices_ptr = None
    self.vertices_shape = None


def _initialize_render_particles_cpu(self):
    n = self.mpm_model.struct.n_particles
    capacity = self.mpm_model.max_n_particles
    self.pcd.visual_body.set_rendered_point_count(n)
    scales = np.zeros(capacity, dtype=np.float32)
    scales[:n] = self.mpm_model.struct.particle_radius
    self._render_colors[:] = 0.0
    self._render_colors[:n, :3] = self.mpm_model.mpm_particle_colors
    self.pcd.visual_body.set_attribute("scale", scales)
    self.pcd.visual_body.set_attribute("color", self._render_colors)


def _update_render_cpu(self):
    n = self.mpm_model.struct.n_particles
    self._render_positions[:n] = self.mpm_states[0].struct.particle_q.numpy()[:n]
    self.pcd.visual_body.set_attribute("position", self._render_positions)
    from mani_skill2.envs.sapien_env import BaseEnv

    BaseEnv.update_render(self)


def _copy_array_to_numpy_cpu(self, array, length):
    return np.array(array.numpy()[:length], copy=True)


def activate_cpu() -> None:
    configure_rendering()
    warp = import_bundled_warp()
    _patch_warp(warp)
    _patch_mpm_envs(warp)
