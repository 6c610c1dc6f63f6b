"""ManiSkill2's particle-shape contacts on the CPU path, made only for the pairs that can touch.

Each MPM substep ``create_soft_contacts`` tests every particle against every rigid shape (Hang-v0:
3,636 particles x 18 shapes) and records a contact wherever the shape's signed distance ``d`` is below a
margin of 0.1 m. An SDF volume is sampled clamped to its box, so a particle far outside it reads the
distance stored on the box's border (0.009-0.02 m) and becomes a contact too: Hang-v0 records about
48,000 per substep. ``eval_soft_contacts`` then returns at once for every contact with
``c = dot(n, x - b) - radius > 0`` (``b`` is the contact point ``x - n d`` carried back into the body, so
``c`` is ``d - radius`` up to float rounding), and it runs over all 65,536 contact slots, not the count.

Here a pair is skipped only where the kernel would compute ``d`` above the particle radius plus
``CLEARANCE`` and a unit normal, so that its contact would be inert. For a box, sphere or capsule that is
outside the shape's bounding box grown by the radius and the clearance (there ``d`` is the true
distance). For an SDF volume it is outside the sampled box, where the sample blends the 2x2 border
cells of one face: the particle is skipped when the face cell it lands on, and the cells around it (for
rounding), have distances that clear the radius and normals with pairwise positive dot products (so
their blend cannot be zero, which would normalise to a zero normal and leave friction live). Meshes
are never skipped (a mesh's inside test is not bounded by its box). Per substep the particles go into
each shape's frame, and ``create_soft_contacts`` runs, through the launch list (``cpu_path``), over the
other pairs in the original order. It records the same live contacts in the same order, so
``eval_soft_contacts``, now launched over the count only, applies the same forces in the same order:
the step is bit for bit the full launch's (the test compares them). Pairs are skipped only where the
full launch could not overflow the contact slots (particles x shapes <= slots), since an overflow
drops contacts by their place in the list.
"""

from __future__ import annotations

import ctypes
import weakref

import numpy as np

from common.envs.mpm_grid import launch_list_setter

CREATE_KERNEL = "create_soft_contacts"
EVAL_KERNEL = "eval_soft_contacts"
CLEARANCE = 1e-4
"""How far (m) ``d`` must exceed the particle radius for a pair to be skipped: 100x float32 rounding."""
GEO_SPHERE, GEO_BOX, GEO_CAPSULE, GEO_DENSE_VOLUME = 0, 1, 2, 7


class _DenseVolumeCpu(ctypes.Structure):
    """Warp's ``volume::DenseVolumeCPU`` (dense_volume.h), read from the id a shape holds."""

    _fields_ = [("data", ctypes.c_void_p), ("shape", ctypes.c_int * 3), ("position", ctypes.c_float * 3),
                ("rotation", ctypes.c_float * 4), ("scale", ctypes.c_float * 3)]


def quaternion_matrices(quaternions: np.ndarray) -> np.ndarray:
    """Rotation matrices of Warp quaternions (x, y, z, w), shape (..., 3, 3), in float64."""
    x, y, z, w = np.moveaxis(np.asarray(quaternions, dtype=np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


REACH_ALWAYS, REACH_PRIMITIVE, REACH_VOLUME = 0, 1, 2
"""Kinds of shape for ``contact_kernels.list_live_pairs``: never skipped, bounding box, sampled box."""


class ShapeReaches:
    """What the pair-listing kernel needs about a model's shapes, built once per model: per shape its kind,
    extent (grown half extents, or a volume's last sample index per axis), the affine map from its
    frame to its test coordinates, and for volumes the safe flags of each face's cells."""

    def __init__(self, geo_types, geo_ids, geo_scales, radius: float):
        self.radius = radius
        count = len(geo_types)
        self.kinds = np.zeros(count, dtype=np.int32)
        self.extents = np.zeros((count, 3), dtype=np.float64)
        self.frame_maps = np.tile(np.eye(3), (count, 1, 1))
        self.frame_offsets = np.zeros((count, 3))
        self.face_offsets = np.zeros(count * 6, dtype=np.int32)
        self.face_columns = np.ones(count * 6, dtype=np.int32)
        tables: list[np.ndarray] = []
        filled = 0
        for shape, described in enumerate(zip(geo_types, geo_ids, geo_scales, strict=True)):
            geo_type, geo_id, geo_scale = int(described[0]), int(described[1]), described[2]
            if geo_type in (GEO_BOX, GEO_SPHERE, GEO_CAPSULE):
                self.kinds[shape] = REACH_PRIMITIVE
                self.extents[shape] = _grown_half_extents(geo_type, geo_scale, radius)
            elif geo_type == GEO_DENSE_VOLUME and geo_id and float(geo_scale[0]) > 0:
                volume = _DenseVolumeCpu.from_address(geo_id)
                dims = np.array(volume.shape[:], dtype=np.int64)
                if (dims < 2).any():
                    continue
                self.kinds[shape] = REACH_VOLUME
                self.extents[shape] = dims - 1
                index_map = _volume_index_map(volume, float(geo_scale[0]))
                self.frame_maps[shape], self.frame_offsets[shape] = index_map
                for face, table in enumerate(_face_tables(volume, dims, float(geo_scale[0]), radius)):
                    self.face_offsets[shape * 6 + face] = filled
                    self.face_columns[shape * 6 + face] = table.shape[1]
                    tables.append(table.reshape(-1))
                    filled += table.size
        self.face_safe = (np.concatenate(tables) if tables else np.zeros(1)).astype(np.int32)


def _grown_half_extents(geo_type: int, geo_scale: np.ndarray, radius: float) -> np.ndarray:
    """A box, sphere or capsule's bounding half extents grown by radius and clearance: outside them the
    true distance that the kernel computes exceeds the radius by the clearance."""
    if geo_type == GEO_BOX:
        half = np.abs(np.asarray(geo_scale, dtype=np.float64))
    elif geo_type == GEO_SPHERE:
        half = np.full(3, abs(float(geo_scale[0])))
    else:  # a capsule along x: half width + cap radius, then the cap radius
        caps, half_width = abs(float(geo_scale[0])), abs(float(geo_scale[1]))
        half = np.array([half_width + caps, caps, caps])
    return half + radius + CLEARANCE


def _volume_index_map(volume: _DenseVolumeCpu, geo_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The affine map from the shape frame to the sampler's index coordinates (``world_to_index`` of
    ``x / geo_scale``, less the sampler's half-cell shift)."""
    rotation = quaternion_matrices(np.array(volume.rotation[:]))
    inverse_scale = 1.0 / np.array(volume.scale[:], dtype=np.float64)
    position = np.array(volume.position[:], dtype=np.float64)
    frame_map = (inverse_scale[:, None] * rotation.T) / geo_scale
    return frame_map, -inverse_scale * position - 0.5


def _face_tables(volume: _DenseVolumeCpu, dims: np.ndarray, geo_scale: float,
                 radius: float) -> list[np.ndarray]:
    """Per face (x lower, x upper, y lower, ...), the robustly safe flags of its cells, indexed by the
    cells of the other two axes in order."""
    count = int(np.prod(dims)) * 4
    data = np.ctypeslib.as_array(ctypes.cast(volume.data, ctypes.POINTER(ctypes.c_float)), shape=(count,))
    cells = data.reshape(*dims, 4)
    return [_robustly_safe_cells(np.take(cells, layer, axis=axis), geo_scale, radius)
            for axis in range(3) for layer in (0, -1)]


def _robustly_safe_cells(face: np.ndarray, geo_scale: float, radius: float) -> np.ndarray:
    """(cells, cells) flags of a face layer of voxels (distance in channel 3, normal in 0-2): True where
    the cell and its eight neighbours each have all four corner distances above radius + clearance and
    pairwise positive normal dot products, so that a blend of them clears the radius and normalises to
    a unit vector. The neighbours cover a float32 rounding that picks the next cell."""
    corners = [face[:-1, :-1], face[1:, :-1], face[:-1, 1:], face[1:, 1:]]
    safe = np.ones((face.shape[0] - 1, face.shape[1] - 1), dtype=bool)
    for corner in corners:
        safe &= corner[..., 3] * geo_scale > radius + CLEARANCE
    for first in range(4):
        for second in range(first + 1, 4):
            safe &= np.einsum("...i,...i->...", corners[first][..., :3], corners[second][..., :3]) > 0
    padded = np.pad(safe, 1, mode="edge")
    robust = np.ones_like(safe)
    for dx in (0, 1, 2):
        for dy in (0, 1, 2):
            robust &= padded[dx:dx + safe.shape[0], dy:dy + safe.shape[1]]
    return robust


class ContactTrimmedLaunch:
    """Stands in for ``wp.launch`` in ManiSkill2's MPM simulator module; ``enabled = False`` launches
    both contact kernels over their whole ranges again (the benchmark's and the test's reference).
    ``warp`` is the loaded Warp and ``list_live_pairs`` the kernel of ``contact_kernels``. The simulator
    sets ``particle_radius`` (the distance ``eval_soft_contacts`` subtracts) before each substep, since
    tasks differ (Fill-v0 0.0025 m, Hang-v0 0.005 m); without it creation launches are not trimmed."""

    def __init__(self, launch, warp, list_live_pairs):
        self._launch = launch
        self._warp = warp
        self._list_pairs = list_live_pairs
        self.enabled = True
        self.pairs_listed = 0  # pairs the trimmed creation launches ran, of ...
        self.pairs_in_full = 0  # ... the pairs their full launches would have run
        self.particle_radius: float | None = None  # the simulated model's, set before each substep
        self._models: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    def __call__(self, kernel, dim, inputs=(), *args, **kwargs):
        if self.enabled and kernel.key == CREATE_KERNEL:
            listed = self._candidate_pairs(inputs)
            if listed is not None:
                set_tids = launch_list_setter(kernel.module, kwargs.get("device", "cpu"))
                set_tids(ctypes.cast(listed[0], ctypes.POINTER(ctypes.c_int)), listed[1])
                try:
                    return self._launch(kernel, dim, inputs, *args, **kwargs)
                finally:
                    set_tids(None, 0)
        elif self.enabled and kernel.key == EVAL_KERNEL:
            dim = min(max(int(inputs[5].numpy()[0]), 0), int(dim))
        return self._launch(kernel, dim, inputs, *args, **kwargs)

    def _candidate_pairs(self, inputs) -> tuple[int, int] | None:
        """(address, length) of the launch indices (shape-major, as the kernel decodes them) of the pairs
        that may make a live contact, in ascending order, or None for the whole range."""
        (count, particle_q, body_q, shape_transform, shape_body, shape_geo_type, shape_geo_id,
         shape_geo_scale, _margin, _contact_count, *_rest, contact_max) = inputs
        count = int(count)
        shapes = shape_body.shape[0]
        radius = self.particle_radius
        if radius is None or count == 0 or count * shapes > int(contact_max):
            return None
        if not np.isfinite(particle_q.numpy()[:count]).all():
            return None
        lister = self._models.get(shape_geo_id)
        if lister is None or lister.reaches.radius != radius:
            reaches = ShapeReaches(shape_geo_type.numpy(), shape_geo_id.numpy(), shape_geo_scale.numpy(),
                                   radius)
            lister = _PairLister(self._warp, reaches)
            self._models[shape_geo_id] = lister
        listed = lister.list(self._launch, self._list_pairs, count, particle_q, body_q, shape_transform,
                             shape_body)
        self.pairs_listed += listed[1]
        self.pairs_in_full += count * shapes
        return listed


class _PairLister:
    """A model's shape reaches as Warp arrays for ``list_live_pairs``, and the pair list it fills."""

    def __init__(self, warp, reaches: ShapeReaches):
        self.reaches = reaches
        self._warp = warp
        self.kinds = warp.array(reaches.kinds, dtype=int, device="cpu")
        self.extents = warp.array(reaches.extents.astype(np.float32), dtype=warp.vec3, device="cpu")
        self.maps = warp.array(reaches.frame_maps.astype(np.float32), dtype=warp.mat33, device="cpu")
        self.offsets = warp.array(reaches.frame_offsets.astype(np.float32), dtype=warp.vec3, device="cpu")
        self.face_offsets = warp.array(reaches.face_offsets, dtype=int, device="cpu")
        self.face_columns = warp.array(reaches.face_columns, dtype=int, device="cpu")
        self.face_safe = warp.array(reaches.face_safe, dtype=int, device="cpu")
        self.count = warp.zeros(1, dtype=int, device="cpu")
        self.pairs = warp.zeros(1, dtype=int, device="cpu")

    def list(self, launch, kernel, count: int, particle_q, body_q, shape_transform,
             shape_body) -> tuple[int, int]:
        """(address, length) of the pairs, as an int32 array the launch list can point at."""
        shapes = len(self.reaches.kinds)
        if self.pairs.shape[0] < count * shapes:
            self.pairs = self._warp.zeros(count * shapes, dtype=int, device="cpu")
        self.count.numpy()[0] = 0
        inputs = [count, particle_q, body_q, shape_transform, shape_body, self.kinds, self.extents, self.maps,
                  self.offsets, self.face_offsets, self.face_columns, self.face_safe, self.count, self.pairs]
        launch(kernel, dim=shapes, inputs=inputs, device="cpu")
        return self.pairs.ptr, int(self.count.numpy()[0])
