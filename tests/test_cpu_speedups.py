"""The faster CPU soft-body step is the same simulation: the kernel build chosen per CPU, contacts made
only for the pairs that can touch, launches without Warp's Python cost and body poses written in
place give the steps of the portable build with ManiSkill2's own launches, bit for bit."""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from common.envs.errors import EnvError
from common.envs.kernel_flags import (
    BUILD_VARIABLE,
    PORTABLE_FLAGS,
    X86_64_V3_FEATURES,
    X86_64_V3_FLAGS,
    choose_build,
    cpu_features,
)
from common.envs.levels import synthetic_level_dir
from common.envs.mpm_contacts import (
    CLEARANCE,
    GEO_BOX,
    GEO_CAPSULE,
    GEO_DENSE_VOLUME,
    GEO_SPHERE,
    REACH_ALWAYS,
    REACH_PRIMITIVE,
    REACH_VOLUME,
    ShapeReaches,
    _DenseVolumeCpu,
    _robustly_safe_cells,
)

RADIUS = 0.005


def test_the_build_follows_the_cpu_and_an_override_is_checked():
    assert choose_build(X86_64_V3_FEATURES | {"sse2", "avx512f"}) == "x86-64-v3"
    assert choose_build(frozenset({"sse2", "avx", "fma"})) == "portable"  # no AVX2: the old flags
    assert choose_build(X86_64_V3_FEATURES, "portable") == "portable"
    assert choose_build(X86_64_V3_FEATURES, "auto") == "x86-64-v3"
    with pytest.raises(EnvError, match="lacks avx2"):
        choose_build(X86_64_V3_FEATURES - {"avx2"}, "x86-64-v3")
    with pytest.raises(EnvError, match="not a kernel build"):
        choose_build(X86_64_V3_FEATURES, "native")
    assert "-ffp-contract=off" in X86_64_V3_FLAGS and "-march=x86-64-v3" in X86_64_V3_FLAGS
    assert not any(flag.startswith("-march") for flag in PORTABLE_FLAGS)


def test_cpu_features_come_from_the_first_processor(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2\n\nprocessor\t: 1\nflags\t\t: fpu\n")
    assert cpu_features(cpuinfo) == {"fpu", "sse2", "avx2"}
    assert cpu_features(tmp_path / "missing") == frozenset()


def test_each_build_has_its_own_kernel_cache(monkeypatch):
    from common.envs.cpu_path import kernel_cache_dir

    codegen = SimpleNamespace(cpu_module_header="h", cpu_module_template="m", cpu_kernel_template="k",
                              cpu_function_template="f")
    monkeypatch.setenv(BUILD_VARIABLE, "portable")
    portable = kernel_cache_dir(codegen)
    if X86_64_V3_FEATURES <= cpu_features():
        monkeypatch.setenv(BUILD_VARIABLE, "x86-64-v3")
        assert kernel_cache_dir(codegen) != portable
    monkeypatch.setattr(codegen, "cpu_kernel_template", "k2")
    monkeypatch.setenv(BUILD_VARIABLE, "portable")
    assert kernel_cache_dir(codegen) != portable


def face_layer(rows: int, columns: int, distance: float = 0.02, normal=(0.0, 0.0, 1.0)) -> np.ndarray:
    face = np.zeros((rows, columns, 4), np.float32)
    face[..., :3] = normal
    face[..., 3] = distance
    return face


def test_a_face_cell_is_safe_only_if_it_and_its_neighbours_clear_the_radius_with_normals_that_agree():
    assert _robustly_safe_cells(face_layer(6, 7), 1.0, RADIUS).all()
    opposed = face_layer(8, 8)
    opposed[4, 4, :3] = (0.0, 0.0, -1.0)  # blends with its neighbours to a zero normal
    safe = _robustly_safe_cells(opposed, 1.0, RADIUS)
    assert not safe[3:5, 3:5].any()  # the four cells that blend the voxel
    assert not safe[2:6, 2:6].any()  # and the cells next to them (rounding may pick them)
    assert safe[0, 0] and safe[6, 6] and safe[0, 6]
    near = face_layer(5, 5, distance=RADIUS + CLEARANCE / 2)
    assert not _robustly_safe_cells(near, 1.0, RADIUS).any()
    assert _robustly_safe_cells(face_layer(5, 5, distance=0.004), 2.0, RADIUS).all()  # scaled distance


class SyntheticVolume:
    """A DenseVolumeCPU in this process's memory, as Warp's dense_volume_create_host makes it."""

    def __init__(self, cells: np.ndarray, position, scale):
        self.cells = np.ascontiguousarray(cells, dtype=np.float32)
        self.struct = _DenseVolumeCpu()
        self.struct.data = self.cells.ctypes.data
        self.struct.shape[:] = self.cells.shape[:3]
        self.struct.position[:] = position
        self.struct.rotation[:] = (0.0, 0.0, 0.0, 1.0)
        self.struct.scale[:] = scale

    @property
    def id(self) -> int:
        return ctypes.addressof(self.struct)


def test_shape_reaches_describe_each_kind_of_shape():
    cells = np.zeros((4, 5, 6, 4), np.float32)
    cells[..., 2] = 1.0
    cells[..., 3] = 0.03
    cells[1, 1, 0, 2] = -1.0  # on the z-lower face: unsafe cells around it
    volume = SyntheticVolume(cells, position=(-0.1, -0.2, -0.3), scale=(0.01, 0.02, 0.03))
    geo_types = [GEO_DENSE_VOLUME, GEO_BOX, GEO_SPHERE, GEO_CAPSULE, 3]
    geo_ids = [volume.id, 0, 0, 0, 12345]
    scales = np.array([[2.0, 2.0, 2.0], [0.1, 0.2, 0.3], [0.05, 0, 0], [0.02, 0.1, 0], [1, 1, 1]])
    reaches = ShapeReaches(geo_types, geo_ids, scales, RADIUS)
    assert list(reaches.kinds) == [REACH_VOLUME, REACH_PRIMITIVE, REACH_PRIMITIVE, REACH_PRIMITIVE,
                                   REACH_ALWAYS]  # a mesh is never skipped
    np.testing.assert_allclose(reaches.extents[0], [3, 4, 5])  # the last sample index per axis
    grow = RADIUS + CLEARANCE
    np.testing.assert_allclose(reaches.extents[1], np.array([0.1, 0.2, 0.3]) + grow)
    np.testing.assert_allclose(reaches.extents[2], np.full(3, 0.05) + grow)
    np.testing.assert_allclose(reaches.extents[3], np.array([0.12, 0.02, 0.02]) + grow)
    # the first sample's centre, in the shape frame, maps to index 0; one cell on along y to index 1
    centre = 2.0 * (np.array([-0.1, -0.2, -0.3]) + 0.5 * np.array([0.01, 0.02, 0.03]))
    for point, index in ((centre, [0, 0, 0]), (centre + [0, 2.0 * 0.02, 0], [0, 1, 0])):
        np.testing.assert_allclose(reaches.frame_maps[0] @ point + reaches.frame_offsets[0], index,
                                   atol=1e-5)  # float32 position and scale
    np.testing.assert_allclose(reaches.frame_maps[1], np.eye(3))
    z_lower = reaches.face_safe[reaches.face_offsets[4]:][:reaches.face_columns[4] * 3].reshape(3, 4)
    assert not z_lower[:3, :3].any() and z_lower[:, 3].all()  # cells next to (1, 1) and their neighbours
    assert reaches.face_safe[reaches.face_offsets[5]:][:12].all()  # z upper: all safe


SOFT_BODY_TASKS = ["Fill-v0", "Hang-v0", "Excavate-v0", "Pour-v0", "Pinch-v0", "Write-v0"]


def played_digests(env, steps: int) -> list[str]:
    from common.envs.physics_trace import ACTION_SCALE, state_digest

    env.reset(seed=3)
    rng = np.random.default_rng(3)
    low, high = env.action_space.low, env.action_space.high
    digests = []
    for _ in range(steps):
        env.step((rng.uniform(low, high) * ACTION_SCALE).astype(np.float32))
        digests.append(state_digest(env))
    return digests


@pytest.mark.slow
@pytest.mark.parametrize("task", SOFT_BODY_TASKS)
def test_trimmed_contact_launches_give_the_steps_of_full_ones_bit_for_bit(task, tmp_path):
    from common.envs import EnvConfig, make_env
    from common.envs.mpm_contacts import ContactTrimmedLaunch

    level_dir = synthetic_level_dir(task, tmp_path / "levels")
    env = make_env(EnvConfig(task=task, sim_device="cpu", n_points=256, level_dir=level_dir))
    contacts = sys.modules["warp_maniskill.mpm.mpm_simulator"].wp.launch._launch
    try:
        assert isinstance(contacts, ContactTrimmedLaunch) and contacts.enabled
        trimmed = played_digests(env, steps=3)
        listed, in_full = contacts.pairs_listed, contacts.pairs_in_full
        contacts.enabled = False
        full = played_digests(env, steps=3)
        model = env.unwrapped.mpm_model
        shapes = model.shape_geo_type.numpy()
        for shape, source in enumerate(model.shape_geo_src):
            if shapes[shape] == GEO_DENSE_VOLUME:  # the volume read through its id is the one built
                described = _DenseVolumeCpu.from_address(int(model.shape_geo_id.numpy()[shape]))
                assert tuple(described.shape) == source.data.shape[:3]
    finally:
        contacts.enabled = True
        env.close()
    assert trimmed == full
    assert len(set(trimmed)) == len(trimmed)  # the state changed every step
    if model.shape_count:
        assert 0 < listed < in_full, (listed, in_full)  # pairs were skipped, and some were run


def traced_digests(task: str, build: str, speedups_off: str, level_dir: str | None) -> list[str]:
    from common.envs.cpu_path import SPEEDUPS_OFF_VARIABLE

    variables = {**os.environ, BUILD_VARIABLE: build, SPEEDUPS_OFF_VARIABLE: speedups_off}
    command = [sys.executable, "-m", "common.envs.physics_trace", "--task", task, "--steps", "3"]
    if level_dir:
        command += ["--level-dir", level_dir]
    result = subprocess.run(command, capture_output=True, text=True, timeout=1800, env=variables)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])["digests"]


@pytest.mark.slow
@pytest.mark.parametrize("task", SOFT_BODY_TASKS)
def test_the_fast_cpu_path_gives_the_steps_of_maniskill2s_own_bit_for_bit(task, tmp_path):
    """This CPU's kernel build with every speedup against the portable build with none (ManiSkill2's
    own launches), one process each, since a process builds and loads its kernels once."""
    from common.envs.cpu_path import SPEEDUPS

    level_dir = synthetic_level_dir(task, tmp_path / "levels")
    reference = traced_digests(task, "portable", ",".join(SPEEDUPS), level_dir)
    fast = traced_digests(task, "auto", "", level_dir)
    assert len(reference) == 4 and len(set(reference)) == 4
    assert fast == reference


def test_a_speedup_name_that_does_not_exist_is_refused(monkeypatch):
    from common.envs.cpu_path import SPEEDUPS_OFF_VARIABLE, CpuPathError, speedups_off

    monkeypatch.setenv(SPEEDUPS_OFF_VARIABLE, "contacts, sync")
    assert speedups_off() == {"contacts", "sync"}
    monkeypatch.setenv(SPEEDUPS_OFF_VARIABLE, "contacts,shadows")
    with pytest.raises(CpuPathError, match="names shadows"):
        speedups_off()


@pytest.mark.slow
def test_pictures_without_shadows_change_the_colours_not_the_physics():
    from common.envs import EnvConfig, make_env

    played = {}
    for shadows in (True, False):
        env = make_env(EnvConfig(task="Fill-v0", sim_device="cpu", n_points=256, render_shadows=shadows))
        try:
            lights = env.unwrapped._scene.get_all_lights()
            assert any(light.shadow for light in lights) == shadows
            digests = played_digests(env, steps=2)
            rgb = env.step(np.zeros(env.action_space.shape, np.float32))[0]["rgb"]
        finally:
            env.close()
        played[shadows] = (digests, rgb)
    assert played[True][0] == played[False][0]
    assert not np.array_equal(played[True][1], played[False][1])
