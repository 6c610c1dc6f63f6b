"""The GPU build of ManiSkill2's Warp, checked on a CPU-only machine: the patched sources compile with
NVIDIA's CUDA 13 compiler wheels for sm_80 and sm_90, and the NVRTC linked into that build compiles every
soft-body kernel module for both, as a GPU would at an env's first step. Running it needs a GPU."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from common.cli import run_cli
from common.envs import gpu_path, prepare, warp_bundle

REPO = Path(__file__).resolve().parents[1]


def test_cuda_patches_apply_once_to_the_installed_sources_and_leave_them_alone(tmp_path):
    installed = warp_bundle.installed_warp_dir() / "native" / "warp.cu"
    before = installed.read_text()
    native = tmp_path / "native"
    shutil.copytree(installed.parent, native)
    gpu_path.patch_cuda_sources(native)
    patched = (native / "warp.cu").read_text()
    assert 'dlopen("libcuda.so.1", RTLD_NOW)' in patched and 'dlopen("libcuda.so",' not in patched
    assert "cudaGraphInstantiateWithFlags(&graph_exec, graph, 0)" in patched
    assert "cudaGraphInstantiate(&graph_exec, graph, NULL, NULL, 0)" not in patched
    assert "Found multiple visible CUDA devices" not in patched and "cudaSetDevice(0)" in patched
    assert installed.read_text() == before
    with pytest.raises(gpu_path.GpuPathError, match="reinstall mani-skill2==0.5.3"):
        gpu_path.patch_cuda_sources(native)  # anchors are gone once patched


def test_gencodes_are_machine_code_per_arch_and_ptx_of_the_newest():
    assert gpu_path.gencode_flags((80, 90)) == ["-gencode=arch=compute_80,code=sm_80",
                                                "-gencode=arch=compute_90,code=sm_90",
                                                "-gencode=arch=compute_90,code=compute_90"]
    assert gpu_path.parse_archs("90, 80,90") == (80, 90)
    for bad in ("", "sm_90", "9"):
        with pytest.raises(gpu_path.GpuPathError, match="SM numbers like 80,90"):
            gpu_path.parse_archs(bad)


def test_a_build_is_used_on_the_gpus_it_runs_on(tmp_path, monkeypatch):
    assert gpu_path.build_runs_on((80, 90), 86) == "machine code"  # A10G runs sm_80 code
    assert gpu_path.build_runs_on((80, 90), 90) == "machine code"
    assert gpu_path.build_runs_on((80, 90), 100) == "ptx"  # newer than every build: the driver JITs
    assert gpu_path.build_runs_on((90,), 80) is None
    monkeypatch.setenv("GP2E_CACHE_DIR", str(tmp_path))
    assert gpu_path.cached_build_for(86) is None
    for archs in ((90,), (80, 90)):
        library = gpu_path.warp_cuda_library(archs)
        library.parent.mkdir(parents=True)
        library.touch()
    assert gpu_path.cached_build_for(86) == gpu_path.warp_cuda_library((80, 90))
    assert gpu_path.cached_build_for(75) is None


def test_bad_archs_on_the_command_line_are_one_line_and_exit_2(capsys):
    assert run_cli(prepare.main, ["--cuda", "--cuda-archs", "hopper"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "80,90" in err


def test_no_toolkit_says_where_it_looked_and_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setattr(gpu_path, "_candidate_roots", lambda: [tmp_path])
    with pytest.raises(gpu_path.GpuPathError, match=r"CUDA_HOME.*cuda-build"):
        gpu_path.find_cuda_toolkit()


@pytest.mark.slow
def test_cuda_build_compiles_for_sm80_and_sm90_and_its_nvrtc_compiles_every_soft_body_kernel(tmp_path):
    toolkit = gpu_path.find_cuda_toolkit()  # the cuda-build extra's wheels, installed by deploy/setup.sh
    assert toolkit.version.startswith("13."), toolkit
    environment = {**os.environ, "GP2E_CACHE_DIR": str(tmp_path)}
    result = subprocess.run([sys.executable, "-m", "common.envs.prepare", "--check-kernels"], cwd=REPO,
                            env=environment, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "sm_80, sm_90" in result.stdout
    library = tmp_path / f"warp-cuda-v{gpu_path.GPU_PATH_VERSION}-sm80_90" / "lib" / "warp.so"
    sections = subprocess.run(["readelf", "-S", "-W", str(library)], capture_output=True, text=True).stdout
    assert ".nv_fatbin" in sections  # the core's own kernels, as machine code
    ptx = sorted((library.parent.parent / "ptx-check").glob("*.ptx"))
    modules = {path.name.rsplit("_sm", 1)[0] for path in ptx}
    for expected in ("mpm.mpm_integrator", "mani_skill2.envs.mpm.fill_env", "mani_skill2.envs.mpm.pour_env",
                     "mani_skill2.envs.mpm.write_env", "warp.distance"):
        assert expected in modules, modules
    for path in ptx:
        arch = path.stem.rsplit("_sm", 1)[1]
        assert f".target sm_{arch}" in path.read_text(), path.name
