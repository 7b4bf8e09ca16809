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
    # scale multiplies the vertices before the shift: half the extents scaled by 2 is the same box
    half = Scene(dx, 3, h_factor=1.3).add_obstacle_mesh(trimesh.creation.box(extents=[0.2, 0.2, 0.2]), scale=2.0,
                                                        translate=[0.5, 0.5, 0.2])
    assert half.last_obstacle_count == sc.last_obstacle_count
    np.testing.assert_allclose(np.sort(half._walls[-1], 0), np.sort(walls, 0), atol=1e-9)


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
    # carving: an open mesh has no inside, so only the dx/2 rule removes fluid -- here the 4 plate layers' lattice
    # points, which the fluid block's lattice shares (the rows at dx from the slab stay)
    sc = Scene(0.1, 3).add_fluid_block([0, 0, 0], [1, 1, 1])
    sc.add_obstacle_mesh(plate, thickness=0.4)
    fluid = sc._fluid[0]
    assert len(fluid) == 10 * 10 * (10 - 4)
    assert np.all(np.abs(fluid[:, 2] - 0.5) > 0.2)


def test_submerged_mesh_obstacle_feels_the_buoyancy_and_holds_the_fluid_out():
    # A fixed mesh cube (0.4 m side, V = 0.064 m³) in the middle of a 3D tank of water at rest: the fluid's force
    # on it (model.wall_force) is the buoyancy ρ0 g V (Archimedes: ∮ p n dA of the hydrostatic field), and no
    # fluid particle enters its shell.  Tolerance 3%: the settled 3D hydrostatic pressure is within ~2% of ρgH
    # at this resolution (verification hydrostatic_3d) and the cube is 4 particles on a side; measured +0.8%
    # after 200 steps and -3.1% in the hydrostatic start (before the first step relaxes the lattice).
    import jax
    import jax.numpy as jnp

    from particlejax.core import replace
    from particlejax.core.runner import advance as advance_steps
    from particlejax.sph import step
    from particlejax.sph.model import wall_force

    dx, depth, g = 0.1, 1.0, 9.81
    sc = Scene(dx, 3, h_factor=1.3)
    sc.add_fluid_block([0, 0, 0], [1.0, 1.0, depth]).add_tank([0, 0, 0], [1.0, 1.0, 1.5 * depth])
    sc.add_obstacle_mesh(trimesh.creation.box(extents=[0.4, 0.4, 0.4]), translate=[0.5, 0.5, 0.5])
    c0 = 10.0 * np.sqrt(2 * g * depth)
    state, params = sc.build(sound_speed=c0, reference_density=1000.0, alpha=0.1, delta=0.1, gravity=[0, 0, -g],
                             dt=0.25 * 1.3 * dx / c0, backend="auto")
    xw = np.asarray(state.position) + np.asarray(state.config.origin)
    cube = np.all(np.abs(xw - 0.5) < 0.2, axis=1)
    cube[: state.config.n_fluid] = False
    assert cube.sum() == 4**3
    buoyancy = 1000.0 * g * 0.4**3
    # closest_wall is a running minimum, from the build's (XLA) pass: restart it so the check below sees the steps'
    state = replace(state, closest_wall=jnp.full_like(state.closest_wall, jnp.inf))
    state = jax.jit(lambda s, p: advance_steps(step, s, p, 200))(state, params)
    f = np.asarray(wall_force(state, params, cube))
    assert abs(f[2] / buoyancy - 1.0) < 0.03, f
    assert np.all(np.abs(f[:2]) < 1e-3 * buoyancy), f  # symmetric: no net sideways force
    closest = np.asarray(state.closest_wall)
    assert float(np.min(closest)) > 0.9 * dx  # nothing crossed into the shell (or the tank)
    # ... and the distance was measured (inf, a pass that never saw a wall particle, passed the check above): the rows
    # next to the walls start one dx from them and settle onto the floor
    assert float(np.min(closest)) < 1.5 * dx, float(np.min(closest)) / dx
