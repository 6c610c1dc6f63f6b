"""The Warp kernel that lists the particle-shape pairs that may make a live contact (``mpm_contacts``).

Imported only once the CPU path has loaded ManiSkill2's bundled Warp (``cpu_path.activate_cpu``), which
compiles it like ManiSkill2's own kernels. Each thread takes one shape: it computes the shape's world
pose as ``create_soft_contacts`` does and composes it with a fixed affine map into the shape's test
coordinates (the shape frame for a box, sphere or capsule, the sampler's index coordinates for an SDF
volume), then maps every particle in order (float32 rounding differs from the kernel's by far less
than the spares). Threads run one after another
on the CPU, so the listed pairs come out in ``create_soft_contacts``' own order.
"""

import warp as wp

REACH_ALWAYS = wp.constant(0)
REACH_PRIMITIVE = wp.constant(1)
INDEX_SPARE = wp.constant(1.0e-3)  # cells a particle must lie outside a volume's box (rounding ~1e-5)


@wp.func
def face_cell_safe(face_safe: wp.array(dtype=int), offset: int, columns: int, a: float, b: float,
                   top_a: float, top_b: float):
    """The safe flag of the face cell a clamped sample at (a, b) blends, as the sampler picks it."""
    cell_a = wp.min(int(wp.floor(wp.clamp(a, 0.0, top_a))), int(top_a) - 1)
    cell_b = wp.min(int(wp.floor(wp.clamp(b, 0.0, top_b))), int(top_b) - 1)
    return face_safe[offset + cell_a * columns + cell_b]


@wp.kernel
def list_live_pairs(
    num_particles: int,
    particle_x: wp.array(dtype=wp.vec3),
    body_X_wb: wp.array(dtype=wp.transform),
    shape_X_bs: wp.array(dtype=wp.transform),
    shape_body: wp.array(dtype=int),
    reach_kind: wp.array(dtype=int),
    reach_extent: wp.array(dtype=wp.vec3),
    test_map: wp.array(dtype=wp.mat33),
    test_offset: wp.array(dtype=wp.vec3),
    face_offset: wp.array(dtype=int),
    face_columns: wp.array(dtype=int),
    face_safe: wp.array(dtype=int),
    # outputs
    pair_count: wp.array(dtype=int),
    pairs: wp.array(dtype=int),
):
    shape = wp.tid()
    kind = reach_kind[shape]
    rigid_index = shape_body[shape]
    X_wb = wp.transform_identity()
    if rigid_index >= 0:
        X_wb = body_X_wb[rigid_index]
    X_os = wp.transform_inverse(wp.transform_multiply(X_wb, shape_X_bs[shape]))
    # world -> shape frame -> test coordinates as one affine map
    shape_map = wp.mul(test_map[shape], wp.quat_to_matrix(wp.transform_get_rotation(X_os)))
    shape_offset = wp.mul(test_map[shape], wp.transform_get_translation(X_os)) + test_offset[shape]
    extent = reach_extent[shape]  # grown half extents (primitive) or the last sample index (volume)
    faces = shape * 6
    for particle in range(num_particles):
        live = 1
        if kind != REACH_ALWAYS:
            q = wp.mul(shape_map, particle_x[particle]) + shape_offset
            if kind == REACH_PRIMITIVE:
                if wp.abs(q[0]) > extent[0] or wp.abs(q[1]) > extent[1] or wp.abs(q[2]) > extent[2]:
                    live = 0
            elif q[0] < 0.0 - INDEX_SPARE:
                live = 1 - face_cell_safe(face_safe, face_offset[faces], face_columns[faces], q[1], q[2],
                                          extent[1], extent[2])
            elif q[0] > extent[0] + INDEX_SPARE:
                live = 1 - face_cell_safe(face_safe, face_offset[faces + 1], face_columns[faces + 1], q[1],
                                          q[2], extent[1], extent[2])
            elif q[1] < 0.0 - INDEX_SPARE:
                live = 1 - face_cell_safe(face_safe, face_offset[faces + 2], face_columns[faces + 2], q[0],
                                          q[2], extent[0], extent[2])
            elif q[1] > extent[1] + INDEX_SPARE:
                live = 1 - face_cell_safe(face_safe, face_offset[faces + 3], face_columns[faces + 3], q[0],
                                          q[2], extent[0], extent[2])
            elif q[2] < 0.0 - INDEX_SPARE:
                live = 1 - face_cell_safe(face_safe, face_offset[faces + 4], face_columns[faces + 4], q[0],
                                          q[1], extent[0], extent[1])
            elif q[2] > extent[2] + INDEX_SPARE:
                live = 1 - face_cell_safe(face_safe, face_offset[faces + 5], face_columns[faces + 5], q[0],
                                          q[1], extent[0], extent[1])
        if live == 1:
            index = wp.atomic_add(pair_count, 0, 1)
            pairs[index] = shape * num_particles + particle
