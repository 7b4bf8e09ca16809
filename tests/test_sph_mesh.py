"""SPH obstacles from triangle meshes (Scene.add_obstacle_mesh): lattice sampling of a watertight mesh's shell,
open meshes, carving of fluid, and the geometric helpers against closed forms."""

import numpy as np
import pytest
import trimesh

from particlejax.core import ParameterError
from particlejax.sph import Scene
from particlejax.sph.scene import mesh_distance, winding_number


def test_winding_number_and_distance_of_a_box_are_exact():
    box = trimesh.creation.box(extents=[2.0, 2.0, 2.0])  # [-1, 1]^3
    tri = np.asarray(box.vertices)[np.asarray(box.faces)]
    pts = np.array([[0.0, 0.0, 0.0], [0.5, 0.2, -0.3], [1.5, 0.0, 0.0], [2.0, 2.0, 2.0], [0.0, 0.0, -3.0]])
    np.testing.assert_allclose(winding_number(pts, tri), [1, 1, 0, 0, 0], atol=1e-9)
    # distance to the surface of [-1, 1]^3: 1 - max|x| inside; outside the Euclidean distance to the box
    np.testing.assert_allclose(mesh_distance(pts, tri), [1.0, 0.5, 0.5, np.sqrt(3.0), 2.0], atol=1e-12)


def test_box_mesh_gives_the_lattice_shell_and_carves_the_fluid():
    dx = 0.05
    sc = Scene(dx, 3, h_factor=1.3)
    sc.add_fluid_block([0, 0, 0], [1.0, 1.0, 0.6])
    n_fluid = len(sc._fluid[0])
    box = trimesh.creation.box(extents=[0.4, 0.4, 0.4])  # 8 x 8 x 8 lattice cells, aligned with the fluid lattice
    sc.add_obstacle_mesh(box, translate=[0.5, 0.5, 0.2])
    k = sc.wall_layers  # 3 layers = ceil(2h/dx): the kernel support
    assert sc.last_obstacle_count == 8**3 - (8 - 2 * k) ** 3  # a shell k cells thick, hollow inside
    assert len(sc._fluid[0]) == n_fluid - 8**3  # the fluid inside the box was removed, nothing else
    walls = sc._walls[-1]
    assert np.all(np.abs(walls[:, :2] - 0.5) < 0.2) and np.all((walls[:, 2] > 0) & (walls[:, 2] < 0.4))


def test_sphere_mesh_shell_volume_and_file_round_trip(tmp_path):
    dx, radius = 0.05, 0.25
    ico = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    path = tmp_path / "ball.stl"
    ico.export(path)
    sc = Scene(dx, 3, h_factor=1.3)
    sc.add_obstacle_mesh(str(path), translate=[0.5, 0.5, 0.5])  # loaded from STL by trimesh
    walls = sc._walls[-1]
    r = np.linalg.norm(walls - 0.5, axis=1)
    t = sc.wall_layers * dx
    # every wall particle lies in the shell [R - t, R] (the icosphere is inscribed: its faces are within 1.3% of R)
    assert np.all(r <= radius) and np.all(r >= radius - t - 1e-9)
    # count against the shell volume of the faceted ball (trimesh's exact mesh volume, minus the inner ball):
    # lattice counting error ~ surface area * dx / 2 / dx^3 over two surfaces -> within 10% here
    shell = ico.volume - 4.0 / 3.0 * np.pi * (radius - t) ** 3
    assert abs(len(walls) * dx**3 / shell - 1.0) < 0.10, (len(walls), shell / dx**3)


def test_open_mesh_needs_a_thickness_and_gets_a_slab():
    plate = trimesh.Trimesh(vertices=[[0, 0, 0.5], [1, 0, 0.5], [1, 1, 0.5], [0, 1, 0.5]], faces=[[0, 1, 2], [0, 2, 3]])
    sc = Scene(0.1, 3)
    with pytest.raises(ParameterError, match="thickness must be in"):
        sc.add_obstacle_mesh(plate)
    sc.add_obstacle_mesh(plate, thickness=0.4)
    walls = sc._walls[-1]
    assert np.all(np.abs(walls[:, 2] - 0.5) < 0.2)
    over = np.all((walls[:, :2] > 0) & (walls[:, :2] < 1), axis=1)
    assert over.sum() == 10 * 10 * 4  # 4 layers (z = 0.35 ... 0.65) over the 1 x 1 plate
    # beyond its edges the slab is rounded: points within 0.2 of the edge, none farther
    edge = np.hypot(np.clip(-walls[:, 0], 0, None) + np.clip(walls[:, 0] - 1, 0, None),
                    np.clip(-walls[:, 1], 0, None) + np.clip(walls[:, 1] - 1, 0, None))
    assert np.all(np.hypot(edge, walls[:, 2] - 0.5) < 0.2) and (~over).sum() > 0
    with pytest.raises(ParameterError, match="dim == 3"):
        Scene(0.1, 2).add_obstacle_mesh(plate, thickness=0.4)
