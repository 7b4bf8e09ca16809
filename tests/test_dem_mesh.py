"""Triangle-mesh walls (particlejax.dem.mesh): geometry, one contact per surface point, moving meshes, STL, gradients.

Every physics check compares with an analytic answer or with the analytic plane
wall (``make_walls``) that a flat mesh must reproduce.
"""

import dataclasses
import functools

import jax
import jax.extend.core as jex
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError, precision
from particlejax.core.runner import run
from particlejax.dem import mesh

G = 9.81
R = 0.5


# -- geometry -------------------------------------------------------------------------

def test_closest_point_matches_dense_sampling_in_all_seven_regions():
    rng = np.random.default_rng(0)
    a, b, c = np.array([0.0, 0.0, 0.0]), np.array([2.0, 0.3, 0.1]), np.array([0.4, 1.5, -0.2])
    p = rng.uniform(-1.5, 3.0, size=(300, 3))
    q, region = mesh.closest_point_on_triangle(jnp.asarray(p), jnp.asarray(a), jnp.asarray(b), jnp.asarray(c))
    q, region = np.asarray(q, float), np.asarray(region)
    assert set(region.tolist()) == set(range(7))  # face, three vertices, three edges all visited
    # brute force: dense barycentric sampling of the triangle, edges included
    k = 200
    u, v = np.meshgrid(np.linspace(0, 1, k + 1), np.linspace(0, 1, k + 1), indexing="ij")
    keep = u + v <= 1 + 1e-12
    samples = a + u[keep][:, None] * (b - a) + v[keep][:, None] * (c - a)
    d_brute = np.min(np.linalg.norm(p[:, None, :] - samples[None], axis=2), axis=1)
    d = np.linalg.norm(p - q, axis=1)
    spacing = np.linalg.norm(b - c) / k  # farthest any point of the triangle is from a sample is below this
    assert np.all(d <= d_brute + 1e-5)  # nothing sampled is closer than q
    assert np.all(d_brute - d <= spacing)
    # q lies on the triangle: barycentric coordinates in [0, 1]
    m = np.stack([b - a, c - a], axis=1)
    bary, *_ = np.linalg.lstsq(m, (q - a).T, rcond=None)
    assert np.all(bary > -1e-5) and np.all(bary.sum(0) < 1 + 1e-5)
    assert np.allclose(m @ bary + a[:, None], q.T, atol=1e-5)
    # differentiable in the point: grad |p - q(p)| = (p - q) / |p - q| in every region
    distance = lambda x: jnp.linalg.norm(x - mesh.closest_point_on_triangle(x, jnp.asarray(a), jnp.asarray(b), jnp.asarray(c))[0])  # noqa: E731
    grads = np.asarray(jax.vmap(jax.grad(distance))(jnp.asarray(p[:40])))
    assert np.allclose(grads, (p[:40] - q[:40]) / d[:40, None], atol=1e-4)


def _box_stl(tmp_path, lower, upper):
    import trimesh

    box = trimesh.creation.box(extents=np.subtract(upper, lower))
    box.apply_translation(0.5 * (np.asarray(lower) + np.asarray(upper)))
    path = tmp_path / "box.stl"
    box.export(path)
    return path


def test_stl_round_trip_and_edge_and_vertex_normals(tmp_path):
    """A box written by trimesh as STL loads with shared vertices; edge and corner contacts point at the edge/corner."""
    lower, upper = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 0.0])
    spec = mesh.load_mesh(_box_stl(tmp_path, lower, upper))
    assert spec.triangles.shape == (12, 3) and spec.vertices.shape == (8, 3)  # STL soup merged into 8 corners
    assert np.allclose(spec.vertices.min(0), lower) and np.allclose(spec.vertices.max(0), upper)
    params = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=0.3, gravity=(0.0, 0.0, -G))
    d = 0.98 * R  # 2% overlap
    centres = np.array([
        [0.2, 0.3, d],  # face of the top
        [1.0 + d / np.sqrt(2), 0.1, d / np.sqrt(2)],  # edge x = 1, z = 0 at 45 degrees
        [-1.0 - d / np.sqrt(3), 1.0 + d / np.sqrt(3), d / np.sqrt(3)],  # corner (-1, 1, 0)
        [0.0, -1.0 - d / np.sqrt(2), d / np.sqrt(2)],  # edge y = -1 through a vertex-free span
    ])
    state = dem.init(centres, R, params, dt=1e-3, meshes=spec, max_initial_overlap=0.05)
    _, _, _, info = jax.jit(functools.partial(mesh.mesh_contacts, details=True))(state, params)
    active = np.asarray(info["active"])
    assert np.all(active.sum(1) == 1), active.sum(1)
    closest = np.clip(centres, lower, upper)  # closest point of a box
    for i in range(len(centres)):
        k = int(np.argmax(active[i]))
        expected = (closest[i] - centres[i]) / np.linalg.norm(closest[i] - centres[i])
        assert np.allclose(np.asarray(info["normal"])[i, k], expected, atol=1e-5), i
        assert np.allclose(np.asarray(info["point"])[i, k], closest[i], atol=1e-5), i
        f = float(np.asarray(info["normal_force_magnitude"])[i, k])
        assert f == pytest.approx(1e4 * (R - d), rel=1e-4)  # at rest: the spring alone, k u_n
    # Hertz on a mesh wall (infinite radius): F = 4/3 E* sqrt(R) u^(3/2), E* = G / (1 - nu)
    hertz = dem.HertzMindlin.create(shear_modulus=1e6, poisson_ratio=0.25, normal_damping=0.3)
    _, _, _, info = jax.jit(functools.partial(mesh.mesh_contacts, details=True))(state, hertz)
    f_hertz = np.sum(np.asarray(info["normal_force_magnitude"]), axis=1)
    assert np.allclose(f_hertz, 4.0 / 3.0 * 1e6 / 0.75 * np.sqrt(R) * (R - d) ** 1.5, rtol=1e-4)


# -- one contact on a tessellated floor ---------------------------------------------------

@functools.partial(jax.jit, static_argnums=2)
def _trajectory(state, params, n):
    def body(s, _):
        s = dem.step(s, params)
        extra = ()
        if s.meshes is not None:
            _, _, _, info = mesh.mesh_contacts(s, params, s.meshes.history, details=True)
            extra = (jnp.sum(info["active"], axis=1), jnp.sum(info["normal_force_magnitude"], axis=1))
        return s, (s.position, s.velocity) + extra

    return jax.lax.scan(body, state, None, length=n)


def _rolling_params():
    return dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=2.5e3, normal_damping=0.5, shear_damping=0.2,
                                    friction=0.4, gravity=(0.0, 0.0, -G))


def test_rolling_across_a_tessellated_floor_feels_one_contact_like_a_plane():
    """Two spheres slide then roll diagonally over a 4x4-quad (32-triangle) floor: one along the quads'
    diagonal edges through the shared vertices (0,0), (1,1), one across edges and grid lines at other places."""
    params = _rolling_params()
    mass = 4.0 / 3.0 * np.pi * R**3
    rest = R - mass * G / 1e4
    centres = np.array([[-1.3, -1.3, rest], [-1.4, 0.35, rest]])
    velocity = np.array([[1.0, 1.0, 0.0], [1.1, 0.9, 0.0]])
    floor = mesh.grid_mesh([-3.0, -3.0, 0.0], [3.0, 3.0, 0.0], (6, 6))
    kw = dict(dt=1e-3, velocity=velocity, box=[8.0, 8.0, 4.0], origin=[-4.0, -4.0, -1.0])
    on_mesh = dem.init(centres, R, params, meshes=floor, **kw)
    on_plane = dem.init(centres, R, params, walls=dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]]), **kw)
    n = 2000
    end, (x_mesh, v_mesh, count, f_n) = _trajectory(on_mesh, params, n)
    _, (x_plane, v_plane) = _trajectory(on_plane, params, n)
    count, f_n = np.asarray(count), np.asarray(f_n)
    assert np.all(count == 1), np.unique(count, return_counts=True)
    # crossed the shared vertices and many edges (the first sphere sits exactly above diagonal edges)
    x_mesh = np.asarray(x_mesh)
    assert x_mesh[-1, 0, 0] > 0.1 and x_mesh[-1, 1, 1] > 1.0
    # normal force = m g after settling, in float32 resolution, over every tessellation feature
    assert np.allclose(f_n[200:], mass * G, rtol=1e-5)  # measured: 3e-6
    # the same path as on the analytic plane, sliding and rolling phases alike
    assert np.max(np.abs(x_mesh - np.asarray(x_plane))) < 2e-5
    assert np.max(np.abs(np.asarray(v_mesh) - np.asarray(v_plane))) < 2e-4
    # and the expected physics: pure rolling reaches 5/7 of the initial sliding velocity
    assert np.allclose(np.asarray(v_mesh)[-1, :, :2], 5.0 / 7.0 * velocity[:, :2], rtol=2e-3)
    assert end.meshes.candidates.shape[1] == on_mesh.meshes.capacity


def test_tilted_mesh_drop_matches_tilted_plane_and_restitution():
    theta = np.deg2rad(20.0)
    normal = np.array([-np.sin(theta), 0.0, np.cos(theta)])
    rotation = np.array([[np.cos(theta), 0, -np.sin(theta)], [0, 1, 0], [np.sin(theta), 0, np.cos(theta)]])
    flat = mesh.grid_mesh([-2.0, -2.0, 0.0], [2.0, 2.0, 0.0], (3, 3), alternate=True)
    tilted = mesh.mesh_wall(flat.vertices @ rotation.T, flat.triangles)
    assert np.allclose((flat.vertices @ rotation.T) @ normal, 0.0)
    beta = 0.3
    params = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=beta, gravity=(0.0, 0.0, -G))
    start = np.array([[0.1, 0.05, 0.0]]) + (R + 0.1) * normal
    kw = dict(dt=2e-4, box=[6.0, 6.0, 6.0], origin=[-3.0, -3.0, -3.0])
    n = 1500
    _, (x_mesh, v_mesh, count, _) = _trajectory(dem.init(start, R, params, meshes=tilted, **kw), params, n)
    _, (x_plane, v_plane) = _trajectory(dem.init(start, R, params, walls=dem.make_walls([[0, 0, 0]], [normal]), **kw), params, n)
    assert np.max(np.abs(np.asarray(x_mesh) - np.asarray(x_plane))) < 1e-5
    assert np.max(np.asarray(count)) == 1
    touching = np.asarray(count)[:, 0] == 1
    first = int(np.argmax(touching))
    last = first + int(np.argmax(~touching[first:])) - 1  # end of the first bounce
    assert 0 < first < last < n - 1 and not touching[last + 1]
    vn = np.asarray(v_mesh)[:, 0] @ normal  # leapfrog half-step velocities
    impact, rebound = -vn[first - 1], vn[last + 1]
    mass = 4.0 / 3.0 * np.pi * R**3
    omega = np.sqrt(1e4 / mass)
    expected = _restitution(beta, omega, impact, G * np.cos(theta))
    # without gravity e = exp(-beta pi / sqrt(1 - beta^2)) = 0.372; g cos(theta) during the contact lowers it (0.317)
    assert rebound / impact == pytest.approx(expected, rel=5e-3)
    assert expected < np.exp(-beta * np.pi / np.sqrt(1 - beta**2))


def _restitution(beta, omega, v_in, g_n):
    """Exact rebound/impact speed ratio of the damped spring u'' + 2 beta omega u' + omega^2 u = g_n, u(0) = 0,
    u'(0) = v_in, the contact ending when the overlap u returns to 0 (linear spring-dashpot under gravity)."""
    wd = omega * np.sqrt(1 - beta**2)
    a = -g_n / omega**2
    b = (v_in + beta * omega * a) / wd
    u = lambda t: g_n / omega**2 + np.exp(-beta * omega * t) * (a * np.cos(wd * t) + b * np.sin(wd * t))  # noqa: E731
    t = np.linspace(1e-9, 2 * np.pi / wd, 200001)
    end = t[np.argmax(u(t) < 0)]
    lo, hi = end - (t[1] - t[0]), end
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if u(mid) > 0 else (lo, mid)
    h = 1e-7
    return -(u(lo + h) - u(lo - h)) / (2 * h) / v_in


# -- moving meshes ------------------------------------------------------------------------

def test_moving_meshes_lifting_floor_and_turntable():
    """Two meshes in one scene: a floor lifting at constant speed carries a sphere at its speed (dissipative
    contact); a turntable drags two spheres along its velocity at the contact point, omega z x r."""
    lift, omega, mu = 0.3, 2.0, 0.3
    table = mesh.grid_mesh([-2.0, -2.0, 0.0], [2.0, 2.0, 0.0], (4, 4), angular_velocity=(0.0, 0.0, omega),
                           centre=(0.0, 0.0, 0.0))
    floor = mesh.grid_mesh([4.0, -1.0, 0.0], [6.0, 1.0, 0.0], (2, 2), velocity=(0.0, 0.0, lift))
    params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=2.5e3, normal_damping=0.5, friction=mu,
                                      gravity=(0.0, 0.0, -G))
    mass = 4.0 / 3.0 * np.pi * R**3
    rest = R - mass * G / 1e4
    centres = np.array([[1.0, 0.3, rest], [-0.4, -1.2, rest], [5.2, -0.1, R + 0.01]])
    state = dem.init(centres, R, params, dt=1e-3, meshes=[table, floor], box=[10.0, 6.0, 6.0], origin=[-3.0, -3.0, -1.0])
    n = 800
    end, (x, v, count, f_n) = _trajectory(state, params, n)
    v = np.asarray(v)
    assert np.all(np.asarray(count)[:, :2] == 1)
    # lifting floor: the sphere ends moving with it, pressed by m g
    assert np.allclose(v[-200:, 2, 2], lift, rtol=1e-3)
    assert np.allclose(np.asarray(f_n)[-200:, 2], mass * G, rtol=1e-3)
    # turntable: sliding from the start (k_s dt |v_wall| >> mu m g), so over the first 20 steps the friction
    # force is mu m g along the wall velocity at the contact point, omega z x (x, y) = omega (-y, x)
    dv = v[19, :2, :2] - v[0, :2, :2]
    wall_velocity = omega * np.stack([-centres[:2, 1], centres[:2, 0]], axis=1)
    direction = wall_velocity / np.linalg.norm(wall_velocity, axis=1, keepdims=True)
    assert np.allclose(dv / np.linalg.norm(dv, axis=1, keepdims=True), direction, atol=1e-3)
    assert np.allclose(np.linalg.norm(dv, axis=1), mu * G * 19 * 1e-3, rtol=2e-3)
    # both meshes moved rigidly: the table turned by omega t, the floor rose by lift t
    angle = omega * n * 1e-3
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    vertices = np.asarray(end.meshes.vertices)
    nt = len(table.vertices)
    assert np.allclose(vertices[:nt], table.vertices @ rot.T, atol=1e-4)  # float32, 800 composed rotations: 4.5e-5
    assert np.allclose(vertices[nt:], floor.vertices + [0.0, 0.0, lift * n * 1e-3], atol=2e-5)


# -- rolling resistance ---------------------------------------------------------------------

def test_spin_down_on_a_mesh_floor_matches_the_plane_and_the_moment_cap():
    """rrlinear against a mesh (frictionless contact, so only the rolling moment acts on the spin): one sphere spins
    in place on a vertex shared by 8 triangles, one slides across edges and diagonals while spinning.  Both follow
    omega = omega0 - 5 mu_r g t / (2R) (the moment sits on its cap mu_r R m g), as on the plane wall; the rolling
    history follows the contact across the seams (a reset would re-load the spring and lag the plane)."""
    radius, density, k_n, mu_r = 0.01, 2500.0, 1e5, 0.1
    mass = density * 4.0 / 3.0 * np.pi * radius**3
    contact = dem.LinearContact.create(normal_stiffness=k_n, shear_stiffness=2.0 / 7.0 * k_n, normal_damping=0.5,
                                       gravity=(0.0, 0.0, -G))
    params = dem.DEMParams(contact, rolling=dem.RollingResistance.create(mu_r))
    dt = 0.05 * np.pi * np.sqrt(mass / k_n)
    floor = mesh.grid_mesh([-0.04, -0.04, 0.0], [0.04, 0.04, 0.0], (20, 20), alternate=True)  # vertices every 4 mm
    rest = radius - mass * G / k_n
    centres = np.array([[0.0, 0.0, rest], [-0.012, -0.0252, rest]])
    kw = dict(dt=dt, density=density, velocity=[[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]],
              angular_velocity=[[0.0, 10.0, 0.0], [0.0, 10.0, 0.0]], rotation=True, friction=False,
              box=[0.1, 0.1, 0.04], origin=[-0.05, -0.05, -0.01])
    on_mesh = dem.init(centres, radius, params, meshes=floor, **kw)
    on_plane = dem.init(centres, radius, params, walls=dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]]), **kw)
    assert on_mesh.meshes.rolling.shape == (3, 2, on_mesh.meshes.capacity) and on_mesh.meshes.history is None
    rate = 5.0 * mu_r * G / (2.0 * radius)
    n = int(8.0 / rate / dt)  # down to omega = 2

    def spins(state):
        def body(s, _):
            s = dem.step(s, params)
            return s, (s.angular_velocity, s.position, mesh.active_contact_count(s) if s.meshes is not None else 0)
        return jax.jit(lambda s: jax.lax.scan(body, s, None, length=n))(state)[1]

    w_mesh, x_mesh, count = spins(on_mesh)
    w_plane, _, _ = spins(on_plane)
    assert np.all(np.asarray(count) == 1)
    assert float(x_mesh[-1, 1, 0]) > -0.004  # the slider crossed the grid lines x = -0.008, -0.004 and diagonals
    w_mesh, w_plane = np.asarray(w_mesh, float), np.asarray(w_plane, float)
    assert np.max(np.abs(w_mesh - w_plane)) < 1e-3 * 10.0
    t = dt * np.arange(1, n + 1)
    for i in range(2):
        fit = np.polyfit(t[n // 5:], w_mesh[n // 5:, i, 1], 1)[0]
        assert fit == pytest.approx(-rate, rel=5e-3), i
    assert np.allclose(w_mesh[:, :, [0, 2]], 0.0, atol=1e-6)


def test_rolling_moment_sees_the_mesh_spin():
    """The relative spin of a mesh contact is omega_wall - omega_particle: a sphere turning with a mesh that rotates
    about y feels no rolling moment; one at rest feels k_r omega dt (one step, below the cap), k_r = k_s R^2."""
    radius, k_n, omega, dt = 0.01, 1e5, 3.0, 1e-5
    contact = dem.LinearContact.create(normal_stiffness=k_n, shear_stiffness=2.0 / 7.0 * k_n, gravity=(0.0, 0.0, 0.0))
    params = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.1))
    plate = mesh.grid_mesh([-0.03, -0.02, 0.0], [0.03, 0.02, 0.0], (3, 2), angular_velocity=(0.0, omega, 0.0),
                           centre=(0.0, 0.0, 0.0))
    centres = [[-0.011, 0.0, radius - 1e-4], [0.011, 0.0, radius - 1e-4]]
    state = dem.init(centres, radius, params, dt=dt, density=2500.0, meshes=plate, rotation=True, friction=False,
                     angular_velocity=[[0.0, omega, 0.0], [0.0, 0.0, 0.0]], box=[0.1, 0.1, 0.05], origin=[-0.05, -0.05, -0.02])
    _, torque, new, info = jax.jit(functools.partial(mesh.mesh_contacts, details=True))(
        state, contact, None, rolling=params.rolling)
    assert isinstance(new, mesh.MeshHistory) and new.shear is None
    moment = np.asarray(jnp.sum(info["rolling_moment"], axis=-1))  # (3, N)
    k_r = 2.0 / 7.0 * k_n * radius**2
    assert np.allclose(moment[:, 0], 0.0, atol=1e-9)
    assert moment[1, 1] == pytest.approx(k_r * omega * dt, rel=1e-5)
    assert np.allclose(np.asarray(torque)[:, 1], moment[:, 1], rtol=1e-6, atol=1e-12)  # frictionless: the only moment
    stepped = jax.jit(dem.step)(state, params)
    assert np.allclose(np.asarray(stepped.meshes.rolling).sum(-1), moment, atol=1e-9)  # stored back by mesh.advance


def test_mesh_contacts_refuse_a_rolling_scene_whose_meshes_keep_no_rolling_history():
    """Meshes built without the rolling-moment history (make_mesh_walls(rolling=False)) in a scene with rolling
    resistance: ParameterError naming the fix (a plain ValueError before 8bc3186)."""
    contact = dem.LinearContact.create(normal_stiffness=1e5, gravity=(0.0, 0.0, 0.0))
    params = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.1))
    plate = mesh.grid_mesh([-0.03, -0.02, 0.0], [0.03, 0.02, 0.0], (3, 2))
    state = dem.init([[0.0, 0.0, 0.0099]], 0.01, params, dt=1e-5, density=2500.0, meshes=plate, rotation=True,
                     box=[0.1, 0.1, 0.05], origin=[-0.05, -0.05, -0.02])
    assert state.meshes.rolling is not None
    stripped = dataclasses.replace(state, meshes=dataclasses.replace(state.meshes, rolling=None))
    with pytest.raises(ParameterError, match=r"meshes keep no rolling history.*make_mesh_walls\(rolling=True\)"):
        mesh.mesh_contacts(stripped, contact, None, rolling=params.rolling)


# -- capacity, validation, specialisation ---------------------------------------------------

def test_candidate_overflow_grows_the_list_and_redoes_the_chunk():
    fine = mesh.grid_mesh([-1.0, -1.0, 0.0], [1.0, 1.0, 0.0], (8, 8))  # 128 small triangles
    params = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=0.5, gravity=(0.0, 0.0, -G))
    state = dem.init([[0.05, 0.1, 1.5]], R, params, dt=1e-3, meshes=fine, box=[4.0, 4.0, 4.0], origin=[-2.0, -2.0, -1.0])
    assert state.meshes.capacity == 4  # nothing within reach at the start
    result = run(dem.step, state, params, 1000, save_every=100, frames_per_chunk=10)
    assert result.reallocations >= 1 and result.state.meshes.capacity > 4
    final = result.state
    assert int(mesh.active_contact_count(final)[0]) == 1
    mass = 4.0 / 3.0 * np.pi * R**3
    assert float(final.position[0, 2]) == pytest.approx(R - mass * G / 1e4, abs=2e-4)  # at rest on the floor


@pytest.mark.parametrize(
    "vertices, triangles, word",
    [
        (np.zeros((0, 3)), np.zeros((0, 3), int), "vertices"),
        (np.eye(3), np.zeros((0, 3), int), "triangles"),
        ([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], [[0, 1, 2]], "finite"),
        ([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], "degenerate"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 3]], "indices"),
        # a 5 nm quad passed the area check, then trimesh's vertex merge (1e-8 absolute) collapsed it to a point
        (5e-9 * np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]), [[0, 1, 2], [0, 2, 3]],
         r"degenerate once trimesh merged its vertices closer than ~1e-8"),
    ],
)
def test_bad_meshes_are_refused(vertices, triangles, word):
    with pytest.raises(ParameterError, match=word):
        mesh.mesh_wall(vertices, triangles)


@pytest.mark.parametrize("fraction", [-1.0, float("nan"), 1.0])
def test_a_degenerate_face_check_that_cannot_fire_is_refused(fraction):
    """A negative or NaN min_area_fraction / min_length_fraction made `area <= fraction x edge^2` never true: the
    collinear triangle below (and a zero-length segment) were accepted, with no normal."""
    with pytest.raises(ParameterError, match=r"mesh: min_area_fraction must be (finite and )?in \[0, 1\)"):
        mesh.mesh_wall([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], min_area_fraction=fraction)
    with pytest.raises(ParameterError, match=r"polyline: min_length_fraction must be (finite and )?in \[0, 1\)"):
        mesh.segment_wall([[0, 0], [1, 0], [1, 0]], [[0, 1], [1, 2]], min_length_fraction=fraction)


def test_bad_mesh_scenes_are_refused(tmp_path):
    params = dem.LinearContact.create(normal_stiffness=1e4)
    floor = mesh.grid_mesh([-1.0, -1.0, 0.0], [1.0, 1.0, 0.0], (1, 1))
    with pytest.raises(ParameterError, match="3D mesh but the particles are dim = 2"):
        dem.init([[0.0, 1.0]], R, dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0)), dt=1e-3, meshes=floor)
    with pytest.raises(ParameterError, match="max_initial_overlap"):
        dem.init([[0.0, 0.0, 0.3]], R, params, dt=1e-3, meshes=floor)
    with pytest.raises(ParameterError, match="velocity"):
        mesh.grid_mesh([-1.0, -1.0, 0.0], [1.0, 1.0, 0.0], velocity=(0.0, np.inf, 0.0))
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(ParameterError, match="empty mesh|could not be read"):
        mesh.load_mesh(empty)


def _primitives(jaxpr):
    out = set()
    for eqn in jaxpr.eqns:
        out.add(eqn.primitive.name)
        for value in eqn.params.values():
            for item in value if isinstance(value, (tuple, list)) else (value,):
                if isinstance(item, jex.ClosedJaxpr):
                    out |= _primitives(item.jaxpr)
                elif isinstance(item, jex.Jaxpr):
                    out |= _primitives(item)
    return out


def test_a_scene_without_meshes_traces_no_mesh_code():
    params = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, -G))
    plain = dem.init([[0.0, 0.0, 0.6]], R, params, dt=1e-3, walls=dem.make_walls([[0, 0, 0]], [[0, 0, 1]]))
    with_mesh = dem.init([[0.0, 0.0, 0.6]], R, params, dt=1e-3, meshes=mesh.grid_mesh([-1, -1, 0], [1, 1, 0], (1, 1)))
    assert plain.meshes is None and with_mesh.meshes is not None
    assert "top_k" not in _primitives(jax.make_jaxpr(dem.step)(plain, params).jaxpr)
    assert "top_k" in _primitives(jax.make_jaxpr(dem.step)(with_mesh, params).jaxpr)  # the check can fail


# -- gradients ------------------------------------------------------------------------------

def test_gradient_of_a_mesh_bounce_matches_finite_differences_float64():
    """d(height after a bounce on a tilted mesh)/d(normal_stiffness, normal_damping), float64, against central
    differences (the mesh-against-plane comparisons are the forward tests above)."""
    with precision("float64"):
        theta = np.deg2rad(15.0)
        rotation = np.array([[np.cos(theta), 0, -np.sin(theta)], [0, 1, 0], [np.sin(theta), 0, np.cos(theta)]])
        flat = mesh.grid_mesh([-2.0, -2.0, 0.0], [2.0, 2.0, 0.0], (2, 2))
        tilted = mesh.mesh_wall(flat.vertices @ rotation.T, flat.triangles)
        normal = rotation @ np.array([0.0, 0.0, 1.0])
        params = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=0.3, gravity=(0.0, 0.0, -G))
        state = dem.init(np.array([[0.1, 0.0, 0.0]]) + (R + 0.05) * normal, R, params, dt=5e-4, meshes=tilted,
                         box=[6.0, 6.0, 6.0], origin=[-3.0, -3.0, -3.0])

        def height(k, beta):
            p = dataclasses.replace(params, normal_stiffness=k, normal_damping=beta)
            end, _ = jax.lax.scan(lambda s, _: (dem.step(s, p), None), state, None, length=225)  # in flight after a bounce
            return end.position[0] @ jnp.asarray(normal)

        k0, b0 = jnp.asarray(1e4), jnp.asarray(0.3)
        # one program for the gradient and the finite differences' values (a separate forward was a second compile)
        value_and_grad = jax.jit(jax.value_and_grad(height, argnums=(0, 1)))
        f = lambda k, beta: value_and_grad(k, beta)[0]  # noqa: E731
        grad = value_and_grad(k0, b0)[1]
        # The rebound is piecewise smooth in k: the step at which the overlap turns negative moves by ~1e-6 s per N/m
        # and the last step's dashpot impulse jumps there; a small k step keeps FD off such a switch.
        h_k, h_b = 1.0, 1e-4
        fd_k = (f(k0 + h_k, b0) - f(k0 - h_k, b0)) / (2 * h_k)
        fd_b = (f(k0, b0 + h_b) - f(k0, b0 - h_b)) / (2 * h_b)
        assert float(grad[0]) == pytest.approx(float(fd_k), rel=1e-4)
        assert float(grad[1]) == pytest.approx(float(fd_b), rel=1e-4)
        assert abs(float(grad[1])) > 1e-3  # the damping matters to the rebound


def test_scene_file_meshes_key(tmp_path):
    from particlejax.dem.scene import SceneError, load_scene_text

    path = _box_stl(tmp_path, [-1.0, -1.0, -1.0], [1.0, 1.0, 0.0])
    text = f"""
[scene]
dimension = 3
steps = 10
dt = 1e-4
gravity = [0, 0, -9.81]
[domain]
lower = [-2, -2, -2]
upper = [2, 2, 2]
walls = false
[particles]
generator = "list"
positions = [[0, 0, 0.6]]
radius = 0.5
[contact]
model = "linear"
normal_stiffness = 1e4
[[meshes]]
file = "{path}"
velocity = [0, 0, 0.1]
"""
    scene = load_scene_text(text)
    assert scene.state.meshes.n_triangles == 12
    assert np.allclose(np.asarray(scene.state.meshes.velocity), [[0.0, 0.0, 0.1]])
    with pytest.raises(SceneError, match=r"meshes\[0\].file"):
        load_scene_text(text.replace(str(path), str(tmp_path / "missing.stl")))
    with pytest.raises(SceneError, match=r"meshes\[0\].scale"):
        load_scene_text(text + "scale = -1.0\n")


def test_a_radius_grown_into_a_mesh_floor_rebuilds_the_candidates():
    """Radius expansion (sample preparation) without a move: the candidate list was kept (it was rebuilt on
    displacement only), so a sphere grown 0.1 into a tessellated floor felt nothing. It now bounces off as off a plane."""
    from particlejax.core.runner import rollout
    from particlejax.dem import mesh

    contact = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=0.3, gravity=(0.0, 0.0, 0.0))
    start = np.array([[0.1, 0.2, 0.8]])  # radius 0.5: a gap of 0.3, beyond the skin (0.2): no candidates at init
    on_mesh = dem.init(start, 0.5, contact, dt=1e-3, meshes=mesh.grid_mesh([-2.0, -2.0, 0.0], [2.0, 2.0, 0.0], (4, 4)))
    on_plane = dem.init(start, 0.5, contact, dt=1e-3, walls=dem.box_walls([-5, -5, 0], [5, 5, 10]))
    assert np.all(np.asarray(on_mesh.meshes.candidates) == on_mesh.meshes.n_triangles)  # empty slots only
    heights = []
    for state in (on_mesh, on_plane):
        grown = dataclasses.replace(state, radius=state.radius * 0 + 0.9)  # overlaps the floor by 0.1
        heights.append(float(rollout(dem.step, grown, contact, 100, save_every=100).state.position[0, 2]))
    assert heights[1] > 1.0  # pushed off the plane: it left the contact within ~25 steps at several m/s
    np.testing.assert_allclose(heights[0], heights[1], rtol=1e-5)


def test_mesh_builders_refuse_bad_arguments_by_name(tmp_path):
    """A 2-vector translate, scale "2" or [1, 2, 3] raised raw numpy errors (a NaN translate was blamed on the
    vertices); cells (2.5, 3.9) silently became 2 x 3 and True one; grid_mesh with 2D corners raised an IndexError."""
    path = _box_stl(tmp_path, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    for kwargs, match in ((dict(translate=(1.0, 2.0)), r"translate must be a finite 3-vector"),
                          (dict(translate=(np.nan, 0.0, 0.0)), r"translate must be a finite 3-vector"),
                          (dict(scale="2"), r"scale must be a finite number > 0"),
                          (dict(scale=[1, 2, 3]), r"scale must be a finite number > 0")):
        with pytest.raises(ParameterError, match=match):
            mesh.load_mesh(path, **kwargs)
    for cells in ((2.5, 3.9), (True, 2), (0, 2), (3,)):
        with pytest.raises(ParameterError, match=r"cells must be two integers >= 1"):
            mesh.grid_mesh([0.0, 0.0, 0.0], [1.0, 1.0, 0.0], cells)
        with pytest.raises(ParameterError, match=r"cells must be two integers >= 1"):
            mesh.rectangle_polyline([0.0, 0.0], [1.0, 1.0], cells)
    with pytest.raises(ParameterError, match=r"lower must be a finite 3-vector"):
        mesh.grid_mesh([0.0, 0.0], [1.0, 1.0])
    assert mesh.grid_mesh([0.0, 0.0, 0.0], [1.0, 1.0, 0.0], (np.int64(2), 3)).triangles.shape == (12, 3)
