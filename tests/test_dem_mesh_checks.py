"""Checks of the mesh walls found by the mesh audit: rotating meshes stay rigid in float32, meshes are refused in
periodic boxes, the Love-Weber stress counts mesh-wall contacts, one contact beside a T-junction or an abutting mesh."""

import jax
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError
from particlejax.dem import analysis, mesh


@pytest.mark.parametrize("dim", [2, 3])
def test_a_turning_mesh_stays_a_rotation_in_float32(dim):
    """omega dt = 2e-4: cos rounds to 1 in float32 and each step scaled the mesh by 1 + (omega dt)^2 / 2
    (det 1.002 after 5e4 steps, a drum 0.1 % larger; 2 % over 1e6 steps)."""
    if dim == 3:
        spec = mesh.grid_mesh([-1.0, -1.0, 0.0], [1.0, 1.0, 0.0], (2, 2), angular_velocity=(0.0, 0.0, 2.0),
                              centre=(0.0, 0.0, 0.0))
        pos, box, origin = [[0.0, 0.0, 5.0]], [2.0, 2.0, 2.0], [-1.0, -1.0, 4.0]
    else:
        spec = mesh.polyline_wall([[-1.0, -1.0], [1.0, 1.0]], angular_velocity=2.0, centre=(0.0, 0.0))
        pos, box, origin = [[0.0, 5.0]], [2.0, 2.0], [-1.0, 4.0]
    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0,) * dim)
    state = dem.init(pos, 0.1, contact, dt=1e-4, meshes=spec, box=box, origin=origin)
    n, dt = 50_000, 1e-4
    end = jax.jit(lambda m: jax.lax.fori_loop(0, n, lambda i, m: mesh.advance(m, dt), m))(state.meshes)
    rot = np.asarray(end.orientation[0], np.float64)
    assert np.abs(rot.T @ rot - np.eye(dim)).max() < 1e-6  # was 2e-3
    angle = 2.0 * dt * n
    c, s = np.cos(angle), np.sin(angle)
    exact = np.array([[c, -s], [s, c]]) if dim == 2 else np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(rot, exact, atol=1e-4)  # float32 phase error of 5e4 rounded step angles
    radii = np.linalg.norm(np.asarray(end.vertices, np.float64)[:, :2], axis=1)
    np.testing.assert_allclose(radii, np.linalg.norm(np.asarray(spec.vertices)[:, :2], axis=1), rtol=1e-6)


def test_meshes_are_refused_in_a_periodic_box():
    """Mesh contacts take no periodic image: a particle wrapped across the boundary, 0.45 R from a mesh near the
    other side, felt no force (500 expected)."""
    tri = mesh.mesh_wall([[3.8, -1.0, -1.0], [3.8, 5.0, -1.0], [3.8, 2.0, 5.0]], [[0, 1, 2]])
    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, 0.0))
    with pytest.raises(ParameterError, match=r"meshes cannot be used with periodic=True"):
        dem.init([[0.25, 2.0, 2.0]], 0.5, contact, dt=1e-3, periodic=True, box=[4.0, 4.0, 4.0], meshes=tri)


def test_love_weber_stress_counts_mesh_wall_contacts():
    """Two discs stacked between a floor and a lid, each overlap 0.01: sigma_yy = F (4 r - 2 delta) / V with plane
    walls and with polyline walls (which gave half of it, F (2 r - delta) / V: the wall term left them out)."""
    r, d, k, width = 0.5, 0.01, 1e4, 2.0
    height = 4 * r - 3 * d
    pos = np.array([[0.0, r - d], [0.0, height - r + d]])
    contact = dem.LinearContact.create(normal_stiffness=k, gravity=(0.0, 0.0))
    kw = dict(dt=1e-3, box=[4.0, 4.0], origin=[-2.0, -1.0], max_initial_overlap=0.05)
    planes = dem.init(pos, r, contact, walls=dem.make_walls([[0.0, 0.0], [0.0, height]], [[0.0, 1.0], [0.0, -1.0]]), **kw)
    meshes = dem.init(pos, r, contact, meshes=[mesh.polyline_wall([[-1.0, 0.0], [1.0, 0.0]]),
                                                mesh.polyline_wall([[-1.0, height], [1.0, height]])], **kw)
    volume = width * height
    hand = k * d * (4 * r - 2 * d) / volume
    for state in (planes, meshes):
        assert analysis.love_weber_stress(state, contact, volume=volume)[1, 1] == pytest.approx(hand, rel=1e-5)
    listed = analysis.mesh_contact_list(meshes, contact)
    assert sorted(listed["particle"].tolist()) == [0, 1]
    np.testing.assert_allclose(listed["normal_force"], k * d, rtol=1e-4)
    np.testing.assert_allclose(np.abs(listed["force"][:, 1]), k * d, rtol=1e-4)


# mesh_contacts with its per-slot details, jitted once (called eagerly it compiled ~330 small programs)
_contacts = jax.jit(lambda state, contact: mesh.mesh_contacts(state, contact, None, details=True))


def test_one_contact_beside_a_t_junction_and_between_abutting_meshes():
    """A sphere over a flat floor 0.07 R from a seam: one face contact, F = k delta along z.  A vertex lying on
    another triangle's edge (T-junction), or two meshes meeting there, gave a second edge contact (F_z +75 %)."""
    radius, k, delta = 0.5, 1e4, 0.005
    vertices = np.array([[-1, -1, 0], [0, -1, 0], [0, 1, 0], [-1, 1, 0], [0, 0, 0], [1, -1, 0], [1, 1, 0]], float)
    t_junction = mesh.mesh_wall(vertices, [[0, 1, 2], [0, 2, 3], [1, 5, 4], [4, 5, 6], [4, 6, 2]])
    halves = [mesh.grid_mesh([-1.0, -1.0, 0.0], [0.0, 1.0, 0.0], (1, 1)),
              mesh.grid_mesh([0.0, -1.0, 0.0], [1.0, 1.0, 0.0], (1, 1))]
    contact = dem.LinearContact.create(normal_stiffness=k, gravity=(0.0, 0.0, 0.0))
    centres = np.array([[-0.07 * radius, 0.6, radius - delta], [0.07 * radius, -0.6, radius - delta]])  # either side
    for spec in (t_junction, halves):
        state = dem.init(centres, radius, contact, dt=1e-4, meshes=spec, box=[2.0, 2.0, 2.0], origin=[-1.0, -1.0, -0.5],
                         max_initial_overlap=0.02)
        force, _, _, info = _contacts(state, contact)
        assert np.asarray(info["active"]).sum(axis=1).tolist() == [1, 1]
        np.testing.assert_allclose(np.asarray(force).T, [[0.0, 0.0, k * delta]] * 2, atol=1e-3)


def test_one_contact_beside_the_junction_of_two_polylines():
    """2D: a disc 0.07 R beside the point where two separate collinear polylines meet felt the other polyline's
    end vertex as a second contact (the vertex ids of separate meshes differ)."""
    radius, k, delta = 0.5, 1e4, 0.005
    halves = [mesh.polyline_wall([[-1.0, 0.0], [0.0, 0.0]]), mesh.polyline_wall([[0.0, 0.0], [1.0, 0.0]])]
    contact = dem.LinearContact.create(normal_stiffness=k, gravity=(0.0, 0.0))
    state = dem.init([[-0.07 * radius, radius - delta]], radius, contact, dt=1e-4, meshes=halves, box=[2.0, 2.0],
                     origin=[-1.0, -0.5], max_initial_overlap=0.02)
    force, _, _, info = _contacts(state, contact)
    assert int(np.asarray(info["active"]).sum()) == 1
    np.testing.assert_allclose(np.asarray(force).T, [[0.0, k * delta]], atol=1e-3)
