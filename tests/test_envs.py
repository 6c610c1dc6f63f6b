"""The real ManiSkill2 simulator on the CPU path: every soft-body task and the canary, plus bad input."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.envs import TASKS, EnvConfig, EnvError, cpu_path, make_env, sdf_cache, sim_device, warp_bundle
from common.envs.levels import write_synthetic_pinch_levels, write_synthetic_write_levels

REPO = Path(__file__).resolve().parents[1]
ACTION_DIMS = {"Fill-v0": 7, "Excavate-v0": 7, "Write-v0": 7, "Hang-v0": 8, "Pour-v0": 8, "Pinch-v0": 8,
               "PickCube-v0": 8}
NEAR = 0.004
# At reset Pour's water sits inside the opaque-rendered bottle, so the check looks through it.
OCCLUDERS = {"Pour-v0": ("bottle",)}


@pytest.fixture(scope="session")
def level_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("levels")
    return {
        "Pinch-v0": str(write_synthetic_pinch_levels(root / "pinch", count=2)),
        "Write-v0": str(write_synthetic_write_levels(root / "write", count=2)),
    }


def count_near(points: np.ndarray, targets: np.ndarray, radius: float = NEAR) -> int:
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(targets).query(points)
    return int((distance < radius).sum())


def object_points(env) -> np.ndarray:
    """World positions of what the task manipulates: MPM particles, or PickCube's cube surface."""
    base = env.unwrapped
    if hasattr(base, "get_mpm_state"):
        return base.get_mpm_state()["x"]
    cube = base.obj.pose.p
    offsets = np.stack(np.meshgrid(*[np.linspace(-0.02, 0.02, 9)] * 3), -1).reshape(-1, 3)
    return cube + offsets


def hide_actors(env, names) -> None:
    for actor in env.unwrapped._scene.get_all_actors():
        if actor.name in names:
            for visual in actor.get_visual_bodies():
                visual.set_visibility(0.0)


def hide_objects(env) -> None:
    base = env.unwrapped
    if hasattr(base, "pcd"):
        base.pcd.visual_body.set_rendered_point_count(0)
    else:
        for visual in base.obj.get_visual_bodies():
            visual.set_visibility(0.0)


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_task_makes_resets_steps_and_renders_its_objects(task, level_dirs):
    config = EnvConfig(task=task, sim_device="cpu", obs_frame="world", level_dir=level_dirs.get(task))
    env = make_env(config)
    try:
        obs, _ = env.reset(seed=3)
        n = config.n_points * (2 if task == "Pinch-v0" else 1)
        assert obs["xyz"].shape == (n, 3) and obs["rgb"].shape == (n, 3)
        assert obs["state"].ndim == 1 and obs["state"].shape[0] > 0
        assert all(value.dtype == np.float32 for value in obs.values())
        assert np.isfinite(obs["state"]).all()
        assert env.action_space.shape == (ACTION_DIMS[task],)

        again, _ = env.reset(seed=3)
        for key in ("xyz", "rgb", "state"):
            np.testing.assert_array_equal(obs[key], again[key])
        other, _ = env.reset(seed=4)
        differs = [not np.array_equal(obs[key], other[key]) for key in ("state", "xyz")]
        assert any(differs)

        env.action_space.seed(0)
        for _ in range(2):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert obs["xyz"].shape == (n, 3) and np.isfinite(reward)
            assert "success" in info

        env.reset(seed=3)
        scene = slice(0, config.n_points)
        if task in OCCLUDERS:
            hide_actors(env, OCCLUDERS[task])
        visible = count_near(env.observe()["xyz"][scene], object_points(env))
        hide_objects(env)
        hidden = count_near(env.observe()["xyz"][scene], object_points(env))
        assert visible >= 10 and visible > 3 * hidden, (visible, hidden)
    finally:
        env.close()


@pytest.mark.slow
def test_default_config_processes_in_the_end_effector_frame():
    from common.envs.observation import ObservationProcessor, quat_to_matrix

    env = make_env(task="PickCube-v0", sim_device="cpu")
    try:
        assert env.config.obs_frame == "ee"
        env.reset(seed=0)
        raw = env.last_raw_obs
        in_ee = env.processor(raw, np.random.default_rng(5))
        in_world = ObservationProcessor(frame="world")(raw, np.random.default_rng(5))
        tcp = raw["extra"]["tcp_pose"]
        expected = (in_world["xyz"] - tcp[:3]) @ quat_to_matrix(tcp[3:])
        np.testing.assert_allclose(in_ee["xyz"], expected, atol=1e-5)
        np.testing.assert_allclose(in_ee["state"][21:24], 0.0, atol=1e-5)
    finally:
        env.close()


def test_unknown_task_lists_the_valid_ids():
    with pytest.raises(EnvError) as error:
        EnvConfig(task="Fil-v0")
    for task in TASKS:
        assert task in str(error.value)


def test_cuda_without_a_gpu_is_refused(monkeypatch):
    monkeypatch.setattr(sim_device, "cuda_available", lambda: False)
    with pytest.raises(EnvError, match="no CUDA GPU"):
        sim_device.resolve_sim_device("cuda")
    assert sim_device.resolve_sim_device("auto") == "cpu"


def test_missing_level_assets_give_the_download_command(tmp_path):
    with pytest.raises(EnvError, match="download_asset pinch"):
        make_env(task="Pinch-v0", sim_device="cpu", level_dir=str(tmp_path))


def run_check(*args, env=None):
    return subprocess.run([sys.executable, "-m", "common.envs.check", *args], capture_output=True, text=True,
                          cwd=REPO, env={**os.environ, **(env or {})}, timeout=600)


def test_cli_unknown_task_is_one_line_and_exit_2():
    result = run_check("--task", "Nope-v0")
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().startswith("error: unknown task 'Nope-v0'")
    assert len(result.stderr.strip().splitlines()) == 1


def test_cli_without_vulkan_names_the_setup_command():
    result = run_check("--task", "PickCube-v0", env={"VK_ICD_FILENAMES": "/nonexistent/icd.json"})
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert "no usable Vulkan device" in result.stderr and "bash deploy/setup.sh" in result.stderr


def test_native_patches_fix_the_cpu_interpolation_and_leave_the_install_alone(tmp_path):
    import shutil

    installed = warp_bundle.installed_warp_dir() / "native"
    shutil.copytree(installed, tmp_path / "native")
    cpu_path._patch_native_sources(tmp_path / "native")
    patched = (tmp_path / "native" / "dense_volume.h").read_text()
    assert "c0 * (1 - frac_w) + c1 * frac_w;" in patched
    assert "c1 * (1 - frac_w)" in (installed / "dense_volume.h").read_text()
    assert "dense_volume_create_device" in (tmp_path / "native" / "warp.cpp").read_text().split(
        "#endif // WP_DISABLE_CUDA")[-2]



def test_kernel_builds_run_one_at_a_time_and_a_loaded_module_skips_the_lock(tmp_path):
    """Env actors starting together must not build the same Warp module into the cache at once."""
    import threading
    import time

    building = []
    overlaps = []

    class FakeModule:
        def __init__(self, dll=None):
            self.dll = dll
            self.cuda = None

        def load(self, device):
            building.append(self)
            overlaps.append(len(building))
            time.sleep(0.2)
            building.remove(self)
            return True

    warp_bundle.serialise_kernel_builds(FakeModule, tmp_path)
    threads = [threading.Thread(target=FakeModule().load, args=("cpu",)) for _ in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert overlaps == [1, 1, 1]
    assert FakeModule(dll="loaded").load("cpu") and len(overlaps) == 3


def test_sdf_volumes_round_trip_through_npz_and_refuse_what_would_need_pickle(tmp_path, capsys):
    volume = {"sdf": np.arange(24, dtype=np.float32).reshape(2, 3, 4), "normal": np.ones((2, 3, 4, 3)),
              "position": np.array([0.1, 0.2, 0.3]), "scale": np.full(3, 0.005), "dim": np.array([2, 3, 4])}
    path = tmp_path / "FillEnv.sdf.npz"
    sdf_cache.save_sdf_cache(path, bytes(range(32)), [None, volume, None])
    signature, volumes = sdf_cache.load_sdf_cache(path)
    assert signature == bytes(range(32)) and volumes[0] is None and volumes[2] is None
    assert volumes[1].keys() == volume.keys()
    for name, value in volume.items():
        np.testing.assert_array_equal(volumes[1][name], value)
        assert volumes[1][name].dtype == value.dtype
    with pytest.raises(ValueError, match="not a plain array"):
        ragged = np.array([[1], [1, 2]], object)
        sdf_cache.save_sdf_cache(tmp_path / "ragged.sdf.npz", b"x", [{"sdf": ragged}])
    assert not (tmp_path / "ragged.sdf.npz").exists()

    path.write_bytes(path.read_bytes()[:100])
    assert sdf_cache.load_sdf_cache(path) is None
    assert "FillEnv.sdf.npz cannot be read (" in capsys.readouterr().err
    torn = tmp_path / "cache.sdf"
    torn.write_bytes(b"\x80\x04\x95")  # a pickle ManiSkill2 was writing when it failed
    sdf_cache._keep_built_sdf_cache(torn, tmp_path / "kept.sdf.npz")
    assert "the next start builds it again" in capsys.readouterr().err
    assert not (tmp_path / "kept.sdf.npz").exists()


SDF_CACHE_BUILD = """
import os, sys
from pathlib import Path
from common.envs import EnvConfig, make_env, sdf_cache
sdf_cache.sdf_cache_dir = lambda: Path(sys.argv[1])
forks = []
os.register_at_fork(before=lambda: forks.append(1))
env = make_env(EnvConfig(task="Fill-v0", sim_device="cpu", n_points=64))
obs, _ = env.reset(seed=0)
env.close()
print("forks", len(forks), "points", obs["xyz"].shape[0], flush=True)
"""


@pytest.mark.slow
def test_two_envs_starting_on_an_empty_sdf_cache_build_it_once_without_forking(tmp_path):
    """ManiSkill2 builds a task's SDF cache with a forking multiprocessing.Pool; forked from a Ray
    actor's process it hung for an hour in CI. Built in-process under a lock, two envs starting at once
    build it once and both come up. It is kept as npz, never as a pickle; a damaged file is built again."""
    sdf_dir = tmp_path / "sdf"
    processes = [subprocess.Popen([sys.executable, "-c", SDF_CACHE_BUILD, str(sdf_dir)], cwd=REPO,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for _ in range(2)]
    outputs = [process.communicate(timeout=1800) for process in processes]
    for process, (stdout, stderr) in zip(processes, outputs, strict=True):
        assert process.returncode == 0, stderr[-3000:]
        assert "forks 0 points 64" in stdout, stdout[-3000:]
    assert sum(stdout.count("generating cached SDF volumes") for stdout, _ in outputs) == 1
    cache = sdf_dir / "FillEnv.sdf.npz"
    assert sorted(path.name for path in sdf_dir.iterdir()) == [".sdf-build.lock", "FillEnv.sdf.npz"]
    signature, volumes = sdf_cache.load_sdf_cache(cache)
    assert len(signature) == 32 and any(volume is not None for volume in volumes)
    with np.load(cache, allow_pickle=False) as stored:  # arrays only: nothing in it needs pickle
        assert all(stored[key].dtype != object for key in stored.files)
    complete = cache.read_bytes()
    cache.write_bytes(complete[: len(complete) // 2])
    again = subprocess.run([sys.executable, "-c", SDF_CACHE_BUILD, str(sdf_dir)], cwd=REPO,
                           capture_output=True, text=True, timeout=1800)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "FillEnv.sdf.npz cannot be read (" in again.stderr
    assert "generating cached SDF volumes" in again.stdout and cache.read_bytes() == complete
