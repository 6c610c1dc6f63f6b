"""Robot visual meshes drawn with shared vertices: nearly the same pictures, a third less rendering
on a CPU.

The Panda's visual meshes (ManiSkill2's Collada files) store three vertices for every triangle, each
carrying the triangle's own normal: 404,784 vertices, 69,729 once each shape's repeated positions are
merged. On a software Vulkan device (lavapipe, see ``cpu_path``) vertex work is most of a picture:
both PickCube-v0 cameras take about 65-75 ms with the robot drawn and under 5 ms with it hidden. Each
mesh is therefore rebuilt with every position stored once, indexed, and drawn with flat shading,
which recomputes each triangle's normal from the geometry: the normal the file gave it. The pictures
match the stock ones but for a few pixels (9 of 294,912 over the test's episode: silhouette edges,
and the few triangles whose file normals were not their own), and the two cameras take about 45 ms
(``python -m benchmarks.render``).

A link is rebuilt only where this holds: every shape has a plain material (values, no texture maps,
so UVs do not matter) and its file normals are its triangles' own (at most 0.1 % of a link's
triangles with a vertex normal more than 2.6 degrees off; the Panda's worst link has 0.04 %). Any
other link keeps its file visuals. Each shape becomes a visual body of its own (the stock robot has
one per file), which changes the visual ids in ManiSkill2's Segmentation texture; nothing here reads
them. Only rigid tasks rendered on the CPU path use this (``factory.make_raw_env``): the soft-body
tasks couple robot visual meshes into the MPM solver (their SDF cache is keyed on the mesh bytes),
and their step is physics, not pictures.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

POSITION_DECIMALS = 7  # positions that round to the same 0.1 um grid point are one vertex (metres)
FLAT_NORMAL_COSINE = 0.999  # a vertex normal this close to its triangle's normal is flat shading's
MAX_CURVED_FRACTION = 0.001  # triangles allowed a vertex normal further off, per link
MATERIAL_FIELDS = ("base_color", "specular", "roughness", "metallic", "emission", "transmission", "ior")
TEXTURE_FIELDS = ("diffuse_texture", "roughness_texture", "normal_texture", "metallic_texture",
                  "emission_texture", "transmission_texture")


@dataclass(frozen=True)
class SharedVertexShape:
    """One render shape of a link: its body's pose and scale, welded geometry and material values."""

    pose: tuple[tuple[float, ...], tuple[float, ...]]
    scale: tuple[float, ...]
    vertices: np.ndarray  # (V, 3) float32, each position once
    triangles: np.ndarray  # (T, 3) uint32
    material: dict


_shapes_by_urdf: dict[str, dict[str, list[SharedVertexShape]]] = {}
_installed = False
_wanted = threading.local()  # per thread: an env another thread makes meanwhile keeps stock meshes


def robot_vertex_count(env) -> int:
    """Vertices stored for the robot's visual meshes in ``env``, as the renderer holds them."""
    robot = env.unwrapped.agent.robot
    return sum(shape.mesh.vertices.shape[0] for link in robot.get_links() for body in link.get_visual_bodies()
               for shape in body.get_render_shapes())


def weld(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same triangles over each distinct position once."""
    distinct, index = np.unique(np.round(vertices, POSITION_DECIMALS), axis=0, return_inverse=True)
    return distinct.astype(np.float32), index.reshape(-1)[triangles].astype(np.uint32)


def curved_triangles(vertices: np.ndarray, normals: np.ndarray, triangles: np.ndarray) -> int:
    """How many triangles carry a vertex normal that is not their own (which flat shading would
    replace); degenerate triangles cover no pixel and do not count."""
    corners = vertices[triangles]
    face = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(face, axis=1)
    proper = length > 1e-12
    face = face[proper] / length[proper, None]
    cosine = np.einsum("tkc,tc->tk", normals[triangles[proper]], face).min(axis=1)
    return int(np.sum(cosine < FLAT_NORMAL_COSINE))


def _plain_material(material) -> dict | None:
    """The material's values, or None where a texture map makes it more than values."""
    if any(getattr(material, name) is not None for name in TEXTURE_FIELDS):
        return None
    return {name: getattr(material, name) for name in MATERIAL_FIELDS}


def _read_link_shapes(scene, urdf_path: str, urdf_config: dict) -> dict[str, list[SharedVertexShape]]:
    """Load the robot once into a scratch scene and read back every link's meshes, welded; links that
    fail the module's rule are left out (they keep their file visuals)."""
    scratch = scene.engine.create_scene()
    loader = scratch.create_urdf_loader()
    robot = loader.load(urdf_path, urdf_config)
    shapes: dict[str, list[SharedVertexShape]] = {}
    for link in robot.get_links():
        welded, curved, total, plain = [], 0, 0, True
        for body in link.get_visual_bodies():
            pose = body.local_pose
            for shape in body.get_render_shapes():
                mesh = shape.mesh
                triangles = mesh.indices.reshape(-1, 3)
                material = _plain_material(shape.material)
                plain = plain and material is not None
                curved += curved_triangles(mesh.vertices, mesh.normals, triangles)
                total += len(triangles)
                vertices, triangles = weld(mesh.vertices, triangles)
                welded.append(SharedVertexShape((tuple(pose.p), tuple(pose.q)), tuple(body.scale), vertices,
                                                triangles, material))
        if welded and plain and curved <= MAX_CURVED_FRACTION * total:
            shapes[link.get_name()] = welded
    scratch.remove_articulation(robot)
    return shapes


def _build_material(renderer, values: dict):
    material = renderer.create_material()
    for name, value in values.items():
        getattr(material, f"set_{name}")(value)
    return material


def _load_articulation_with_shared_vertices(agent) -> None:
    """``BaseAgent._load_articulation`` with each link visual that passes the rule replaced by its
    welded mesh."""
    import sapien.core as sapien
    from mani_skill2 import format_path
    from mani_skill2.utils.sapien_utils import check_urdf_config, parse_urdf_config

    urdf_path = format_path(str(agent.urdf_path))
    urdf_config = parse_urdf_config(agent.urdf_config, agent.scene)
    check_urdf_config(urdf_config)
    if urdf_path not in _shapes_by_urdf:
        _shapes_by_urdf[urdf_path] = _read_link_shapes(agent.scene, urdf_path, urdf_config)
    link_shapes = _shapes_by_urdf[urdf_path]
    loader = agent.scene.create_urdf_loader()
    loader.fix_root_link = agent.fix_root_link
    builder = loader.load_file_as_articulation_builder(urdf_path, urdf_config)
    renderer = agent.scene.engine.renderer
    for link_builder in builder.get_link_builders():
        shapes = link_shapes.get(link_builder.get_name())
        if shapes is None:
            continue
        link_builder.remove_all_visuals()
        for shape in shapes:
            mesh = renderer.create_mesh(shape.vertices, shape.triangles)
            scale = np.array(shape.scale, np.float32)
            link_builder.add_visual_from_mesh(mesh, sapien.Pose(*shape.pose), scale,
                                              _build_material(renderer, shape.material))
    agent.robot = builder.build(agent.fix_root_link)
    assert agent.robot is not None, f"Fail to load URDF from {urdf_path}"
    agent.robot.set_name(Path(urdf_path).stem)
    for link in agent.robot.get_links():
        if link.get_name() in link_shapes:
            for body in link.get_visual_bodies():
                body.shade_flat = True
    agent.robot_link_ids = [link.get_id() for link in agent.robot.get_links()]


def install() -> None:
    """Route ManiSkill2's robot loading through this module, in this process; it does anything only
    inside ``shared_vertex_robots``."""
    global _installed
    if _installed:
        return
    from mani_skill2.agents.base_agent import BaseAgent

    stock = BaseAgent._load_articulation

    def load_articulation(agent) -> None:
        if getattr(_wanted, "on", False):
            _load_articulation_with_shared_vertices(agent)
        else:
            stock(agent)

    BaseAgent._load_articulation = load_articulation
    _installed = True


@contextmanager
def shared_vertex_robots():
    """Robots loaded inside this block, in this thread, get shared-vertex visuals."""
    install()
    previous = getattr(_wanted, "on", False)
    _wanted.on = True
    try:
        yield
    finally:
        _wanted.on = previous


def use_for(env) -> None:
    """Load ``env``'s robot with shared-vertex visuals whenever it loads it again (ManiSkill2 does that
    on a reset with ``reconfigure``)."""
    raw = env.unwrapped
    load_agent = raw._load_agent

    def load_agent_with_shared_vertices() -> None:
        with shared_vertex_robots():
            load_agent()

    raw._load_agent = load_agent_with_shared_vertices
