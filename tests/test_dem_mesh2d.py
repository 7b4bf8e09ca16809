"""2D polyline walls (particlejax.dem.mesh in 2D): geometry, one contact per surface point, moving walls, rolling
resistance, capacity, validation, gradients.

Every physics check compares with an analytic answer or with the analytic plane wall (``make_walls``) that a flat
polyline must reproduce.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError, precision
from particlejax.core.runner import run
from particlejax.dem import mesh
from particlejax.dem.params import split

G = 9.81
R = 0.5
MASS = math.pi * R**2  # disc of unit density, per unit thickness


def test_closest_point_on_segment_matches_dense_sampling():
    rng = np.random.default_rng(0)
    a, b = np.array([0.2, -0.1]), np.array([1.7, 0.6])
    p = rng.uniform(-1.0, 3.0, size=(300, 2))
    q, region = mesh.closest_point_on_segment(jnp.asarray(p), jnp.asarray(a), jnp.asarray(b))
    q, region = np.asarray(q, float), np.asarray(region)
    assert set(region.tolist()) == {mesh.FACE, mesh.VERTEX_A, mesh.VERTEX_B}
    samples = a + np.linspace(0.0, 1.0, 2001)[:, None] * (b - a)
    d_brute = np.min(np.linalg.norm(p[:, None] - samples[None], axis=2), axis=1)
    d = np.linalg.norm(p - q, axis=1)
    assert np.all(d <= d_brute + 1e-6) and np.all(d_brute - d <= np.linalg.norm(b - a) / 2000)
    assert np.allclose(q[region == mesh.VERTEX_A], a) and np.allclose(q[region == mesh.VERTEX_B], b)
    distance = lambda x: jnp.linalg.norm(x - mesh.closest_point_on_segment(x, jnp.asarray(a), jnp.asarray(b))[0])  # noqa: E731
    grads = np.asarray(jax.vmap(jax.grad(distance))(jnp.asarray(p[:40])))
    assert np.allclose(grads, (p[:40] - q[:40]) / d[:40, None], atol=1e-4)


def _trajectory(state, params, n):
    @jax.jit
    def go(s):
        def body(s, _):
            s = dem.step(s, params)
            out = (s.position, s.velocity, s.angular_velocity)
            if s.meshes is not None:
                _, _, _, info = mesh.mesh_contacts(s, split(params)[0], s.meshes.history, details=True)
                out = out + (mesh.active_contact_count(s), jnp.sum(info["normal_force_magnitude"], axis=1))
            return s, out
        return jax.lax.scan(body, s, None, length=n)
    return go(state)


def _floor(x0=-3.0, x1=3.0, segments=12, **motion):
    xs = np.linspace(x0, x1, segments + 1)
    return mesh.polyline_wall(np.stack([xs, np.zeros_like(xs)], axis=1), **motion)


def test_disc_rolling_across_a_polyline_floor_feels_one_contact_like_a_plane():
    """A disc slides then rolls over a 12-segment floor, crossing 3 shared vertices: exactly one contact every step,
    the plane wall's trajectory, and pure rolling at 2/3 of the sliding speed (disc: I = m R^2 / 2)."""
    params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=2.5e3, normal_damping=0.5,
                                      shear_damping=0.2, friction=0.4, gravity=(0.0, -G))
    rest = R - MASS * G / 1e4
    kw = dict(dt=1e-3, velocity=[[1.2, 0.0]], box=[8.0, 4.0], origin=[-4.0, -1.0])
    on_mesh = dem.init([[-1.3, rest]], R, params, meshes=_floor(), **kw)
    on_plane = dem.init([[-1.3, rest]], R, params, walls=dem.make_walls([[0.0, 0.0]], [[0.0, 1.0]]), **kw)
    n = 2000
    end, (x_mesh, v_mesh, w_mesh, count, f_n) = _trajectory(on_mesh, params, n)
    _, (x_plane, v_plane, w_plane) = _trajectory(on_plane, params, n)
    count, x_mesh = np.asarray(count), np.asarray(x_mesh)
    assert np.all(count == 1), np.unique(count, return_counts=True)
    assert x_mesh[-1, 0, 0] > 0.1  # crossed the shared vertices at x = -1, -0.5 and 0
    assert np.allclose(np.asarray(f_n)[200:], MASS * G, rtol=1e-5)
    assert np.max(np.abs(x_mesh - np.asarray(x_plane))) < 2e-5
    assert np.max(np.abs(np.asarray(v_mesh) - np.asarray(v_plane))) < 2e-4
    assert np.max(np.abs(np.asarray(w_mesh) - np.asarray(w_plane))) < 5e-4
    assert float(v_mesh[-1, 0, 0]) == pytest.approx(2.0 / 3.0 * 1.2, rel=2e-3)
    assert float(w_mesh[-1, 0]) == pytest.approx(-2.0 / 3.0 * 1.2 / R, rel=2e-3)  # rolling in +x: omega_z = -v / R
    assert end.meshes.history.shape == (2, 1, end.meshes.capacity)


def test_disc_on_a_vertex_and_on_segments_gets_the_right_normals():
    """Linear contacts (f = k overlap) on a square outline: outside a convex corner one contact pointing at the
    corner; inside a concave corner two (one per side); over a side's interior, and exactly over a vertex where two
    collinear segments meet, one contact along the side normal."""
    k = 1e4
    params = dem.LinearContact.create(normal_stiffness=k, gravity=(0.0, 0.0))
    square = mesh.rectangle_polyline([0.0, 0.0], [4.0, 4.0], cells=(2, 2))  # vertices every 2 along the sides
    d = 0.98 * R
    centres = np.array([
        [4.0 + d / np.sqrt(2), 4.0 + d / np.sqrt(2)],  # outside the corner (4, 4)
        [d, d],  # inside the corner (0, 0): touches both sides
        [1.3, -d],  # below the bottom side (outside), interior of a segment
        [2.0, 4.0 - d],  # inside under the top side, exactly below the shared vertex (2, 4)
    ])
    state = dem.init(centres, R, params, dt=1e-3, meshes=square, max_initial_overlap=0.05, box=[8.0, 8.0], origin=[-2.0, -2.0])
    force, _, _, info = jax.jit(functools.partial(mesh.mesh_contacts, details=True))(state, params)
    active = np.asarray(info["active"])
    assert active.sum(axis=1).tolist() == [1, 2, 1, 1]
    normals = np.asarray(info["normal"])
    f_n = np.asarray(info["normal_force_magnitude"])
    expected = {0: [[-1 / np.sqrt(2), -1 / np.sqrt(2)]], 1: [[-1.0, 0.0], [0.0, -1.0]], 2: [[0.0, 1.0]], 3: [[0.0, 1.0]]}
    for i, want in expected.items():
        got = normals[i][active[i]]
        assert np.allclose(sorted(got.tolist()), sorted(want), atol=1e-5), (i, got)
        assert np.allclose(f_n[i][active[i]], k * (R - d), rtol=1e-4)
    # the net force pushes each disc off the wall: along the diagonal at the corner, along both sides inside it
    want = k * (R - d) * np.array([[1 / np.sqrt(2), 1 / np.sqrt(2)], [1.0, 1.0], [0.0, -1.0], [0.0, -1.0]])
    assert np.allclose(np.asarray(force).T, want, rtol=1e-4, atol=1e-6 * k * (R - d))


def _restitution(beta, omega, v_in, g_n):
    """Exact rebound/impact speed ratio of u'' + 2 beta omega u' + omega^2 u = g_n, u(0) = 0, u'(0) = v_in, ending when
    u returns to 0 (linear spring-dashpot pressed by gravity's normal part)."""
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


def _tilted(theta, segments=4, half=2.0):
    tangent = np.array([np.cos(theta), np.sin(theta)])
    s = np.linspace(-half, half, segments + 1)
    return mesh.polyline_wall(s[:, None] * tangent), np.array([-np.sin(theta), np.cos(theta)])


def test_tilted_polyline_drop_matches_the_tilted_plane_and_the_spring_dashpot_restitution():
    theta = np.deg2rad(20.0)
    wall, normal = _tilted(theta)
    beta = 0.3
    params = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=beta, gravity=(0.0, -G))
    start = np.array([[0.02, 0.0]]) + (R + 0.1) * normal  # above the vertex at the origin, slides over it
    kw = dict(dt=2e-4, box=[6.0, 6.0], origin=[-3.0, -3.0])
    n = 1500
    _, (x_mesh, v_mesh, _, count, _) = _trajectory(dem.init(start, R, params, meshes=wall, **kw), params, n)
    _, (x_plane, _, _) = _trajectory(dem.init(start, R, params, walls=dem.make_walls([[0.0, 0.0]], [normal]), **kw), params, n)
    assert np.max(np.abs(np.asarray(x_mesh) - np.asarray(x_plane))) < 1e-5
    count = np.asarray(count)[:, 0]
    assert count.max() == 1
    touching = count == 1
    first = int(np.argmax(touching))
    last = first + int(np.argmax(~touching[first:])) - 1
    assert 0 < first < last < n - 1
    vn = np.asarray(v_mesh)[:, 0] @ normal
    impact, rebound = -vn[first - 1], vn[last + 1]
    expected = _restitution(beta, np.sqrt(1e4 / MASS), impact, G * np.cos(theta))
    assert rebound / impact == pytest.approx(expected, rel=5e-3)
    assert expected < np.exp(-beta * np.pi / np.sqrt(1 - beta**2))  # gravity during the contact matters


def test_moving_polylines_conveyor_and_rotating_wall():
    """A conveyor floor moving at u drags a resting disc until it rolls without slip: m v = F t, I w = F R t with
    v + w R = u gives v = u / 3 (disc); the same as on a plane wall moving tangentially at u.  A rotating polyline
    turns rigidly about its centre (2D scalar omega)."""
    u, omega = 0.6, 1.5
    belt = _floor(-4.0, 4.0, 16, velocity=(u, 0.0))
    paddle = mesh.polyline_wall([[6.0, 0.0], [7.0, 0.5], [8.0, 0.0]], angular_velocity=omega, centre=(7.0, 0.0))
    params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=2.5e3, normal_damping=0.5, friction=0.3,
                                      shear_damping=0.5, gravity=(0.0, -G))
    rest = R - MASS * G / 1e4
    kw = dict(dt=1e-3, box=[14.0, 6.0], origin=[-5.0, -3.0])
    state = dem.init([[-1.0, rest]], R, params, meshes=[belt, paddle], **kw)
    plane = dem.init([[-1.0, rest]], R, params, walls=dem.make_walls([[0.0, 0.0]], [[0.0, 1.0]], [[u, 0.0]]), **kw)
    n = 600
    end, (x, v, w, count, _) = _trajectory(state, params, n)
    _, (x_plane, v_plane, w_plane) = _trajectory(plane, params, n)
    assert np.all(np.asarray(count) == 1)
    assert np.max(np.abs(np.asarray(x) - np.asarray(x_plane))) < 2e-5
    assert np.max(np.abs(np.asarray(w) - np.asarray(w_plane))) < 5e-4
    assert float(v[-1, 0, 0]) == pytest.approx(u / 3.0, rel=5e-3)
    assert float(w[-1, 0]) == pytest.approx(2.0 * u / (3.0 * R), rel=5e-3)  # contact point: v + w R = u
    angle = omega * n * 1e-3
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    vertices = np.asarray(end.meshes.vertices)
    nb = len(belt.vertices)
    assert np.allclose(vertices[nb:], (paddle.vertices - [7.0, 0.0]) @ rot.T + [7.0, 0.0], atol=2e-5)
    assert np.allclose(vertices[:nb], belt.vertices + [u * n * 1e-3, 0.0], atol=2e-5)


def test_floor_turning_about_a_far_centre_drags_a_disc_like_a_conveyor_plane():
    """A straight floor turning at omega about a centre D below it: its surface moves at omega x (q - centre) =
    (-omega D, omega x), a conveyor at u = -omega D where the disc rolls (x ~ 0.1).  The disc is dragged along +x to
    v = u / 3, w = 2 u / (3 R) as on the plane wall moving at u (the sign of omega x arm decides the direction)."""
    u, depth = 0.6, 100.0
    floor = _floor(angular_velocity=-u / depth, centre=(0.0, -depth))
    params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=2.5e3, normal_damping=0.5, friction=0.3,
                                      shear_damping=0.5, gravity=(0.0, -G))
    rest = R - MASS * G / 1e4
    kw = dict(dt=1e-3, box=[8.0, 6.0], origin=[-4.0, -3.0])
    n = 300
    _, (_, v, w, count, _) = _trajectory(dem.init([[0.1, rest]], R, params, meshes=floor, **kw), params, n)
    plane = dem.init([[0.1, rest]], R, params, walls=dem.make_walls([[0.0, 0.0]], [[0.0, 1.0]], [[u, 0.0]]), **kw)
    _, (_, v_plane, w_plane) = _trajectory(plane, params, n)
    assert np.all(np.asarray(count) == 1)
    # The floor tilts by omega t (1.8e-3 rad at the end): gravity along it changes v by at most g |omega| t^2 / 2 =
    # 2.6e-3 (w by that / R); measured 1.8e-3 and 3.5e-3.  The wrong sign of omega x arm gives v = -u / 3.
    dv = np.abs(np.asarray(v)[:, 0, 0] - np.asarray(v_plane)[:, 0, 0]).max()
    assert dv < 3e-3, dv
    assert np.abs(np.asarray(w) - np.asarray(w_plane)).max() < 3e-3 / R
    assert float(v[-1, 0, 0]) == pytest.approx(u / 3.0, rel=0.02)
    assert float(w[-1, 0]) == pytest.approx(2.0 * u / (3.0 * R), rel=0.02)


def test_disc_rolling_down_a_tilted_polyline_keeps_its_shear_spring_across_vertices():
    """Rolling down a 20 degree slope the contact carries friction m g sin(theta) / 3 in the shear spring (disc:
    a = 2/3 g sin(theta)); crossing the vertex at s = -0.5 the spring passes to the next segment, so the trajectory is
    the tilted plane's.  Restarting the spring at zero there slips the disc: x off by 1.4e-4, v by 7e-3."""
    theta = np.deg2rad(20.0)
    wall, normal = _tilted(theta, segments=8)  # vertices every 0.5 along the slope
    tangent = np.array([np.cos(theta), np.sin(theta)])
    params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=2.5e3, normal_damping=0.5,
                                      shear_damping=0.2, friction=0.4, gravity=(0.0, -G))
    start = -0.3 * tangent + (R - MASS * G * np.cos(theta) / 1e4) * normal  # at rest on the slope
    kw = dict(dt=1e-3, box=[8.0, 8.0], origin=[-4.0, -4.0])
    n = 600
    _, (x_mesh, v_mesh, w_mesh, count, _) = _trajectory(dem.init(start[None], R, params, meshes=wall, **kw), params, n)
    _, (x_plane, v_plane, w_plane) = _trajectory(
        dem.init(start[None], R, params, walls=dem.make_walls([[0.0, 0.0]], [normal]), **kw), params, n)
    assert np.all(np.asarray(count) == 1)
    assert float(np.asarray(x_mesh)[-1, 0] @ tangent) < -0.6  # rolled over the vertex at s = -0.5
    # tolerances of the flat floor test above (float32 rounding; measured 1e-7, 4e-6 and 1.4e-6)
    dx, dv, dw = (float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                  for a, b in ((x_mesh, x_plane), (v_mesh, v_plane), (w_mesh, w_plane)))
    assert dx < 2e-5 and dv < 2e-4 and dw < 5e-4, (dx, dv, dw)
    # rolling without slip from rest (friction 0.4 > tan(theta) / 3): v = -2/3 g sin(theta) t, w = -v / R
    a_t = 2.0 / 3.0 * G * np.sin(theta) * n * 1e-3
    assert float(np.asarray(v_mesh)[-1, 0] @ tangent) == pytest.approx(-a_t, rel=2e-3)
    assert float(w_mesh[-1, 0]) == pytest.approx(a_t / R, rel=2e-3)


def test_spin_down_on_a_polyline_floor_matches_the_plane_and_the_moment_cap():
    """rrlinear on a polyline: a disc spinning on a frictionless floor (on a shared vertex) decelerates at the cap
    mu_r R m g / I = 2 mu_r g / R, as on the plane wall."""
    radius, density, k_n, mu_r = 0.01, 2500.0, 1e5, 0.1
    mass = density * math.pi * radius**2
    contact = dem.LinearContact.create(normal_stiffness=k_n, shear_stiffness=2.0 / 7.0 * k_n, normal_damping=0.5,
                                       gravity=(0.0, -G))
    params = dem.DEMParams(contact, rolling=dem.RollingResistance.create(mu_r))
    dt = 0.05 * math.pi * math.sqrt(mass / k_n)
    xs = np.linspace(-0.04, 0.04, 9)
    floor = mesh.polyline_wall(np.stack([xs, 0.0 * xs], 1))
    kw = dict(dt=dt, density=density, angular_velocity=np.array([-10.0]), rotation=True, friction=False,
              box=[0.1, 0.05], origin=[-0.05, -0.02])
    start = [[0.0, radius - mass * G / k_n]]
    on_mesh = dem.init(start, radius, params, meshes=floor, **kw)
    on_plane = dem.init(start, radius, params, walls=dem.make_walls([[0.0, 0.0]], [[0.0, 1.0]]), **kw)
    assert on_mesh.meshes.rolling.shape == (1, 1, on_mesh.meshes.capacity) and on_mesh.meshes.history is None
    rate = 2.0 * mu_r * G / radius
    n = int(8.0 / rate / dt)  # down to omega = 2
    _, (_, _, w_mesh, count, _) = _trajectory(on_mesh, params, n)
    _, (_, _, w_plane) = _trajectory(on_plane, params, n)
    w_mesh = -np.asarray(w_mesh)[:, 0].astype(float)
    assert np.all(np.asarray(count) == 1)
    assert np.max(np.abs(w_mesh + np.asarray(w_plane)[:, 0])) < 1e-3 * 10.0
    t = dt * np.arange(1, n + 1)
    fit = np.polyfit(t[n // 5:], w_mesh[n // 5:], 1)[0]
    assert fit == pytest.approx(-rate, rel=5e-3)


def test_candidate_overflow_grows_the_list_and_redoes_the_chunk():
    fine = _floor(-1.0, 1.0, 40)  # 40 segments of 0.05: ~20 within reach of a resting disc
    params = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=0.5, gravity=(0.0, -G))
    state = dem.init([[0.03, 1.2]], R, params, dt=1e-3, meshes=fine, box=[4.0, 4.0], origin=[-2.0, -1.0])
    assert state.meshes.capacity == 4
    result = run(dem.step, state, params, 800, save_every=100, frames_per_chunk=8)
    assert result.reallocations >= 1 and result.state.meshes.capacity > 4
    assert int(mesh.active_contact_count(result.state)[0]) == 1
    assert float(result.state.position[0, 1]) == pytest.approx(R - MASS * G / 1e4, abs=2e-4)


@pytest.mark.parametrize(
    "vertices, segments, word",
    [
        (np.zeros((0, 2)), np.zeros((0, 2), int), "vertices"),
        (np.eye(2), np.zeros((0, 2), int), "segments"),
        ([[0, 0], [np.nan, 1]], [[0, 1]], "finite"),
        ([[0, 0], [1, 0], [1, 0]], [[0, 1], [1, 2]], "degenerate"),
        ([[0, 0], [1, 0]], [[0, 2]], "indices"),
    ],
)
def test_bad_polylines_are_refused(vertices, segments, word):
    with pytest.raises(ParameterError, match=word):
        mesh.segment_wall(vertices, segments)


def test_bad_polyline_scenes_are_refused():
    params = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0))
    with pytest.raises(ParameterError, match="2D mesh but the particles are dim = 3"):
        dem.init([[0.0, 1.0, 0.0]], R, dem.LinearContact.create(normal_stiffness=1e4), dt=1e-3, meshes=_floor())
    with pytest.raises(ParameterError, match="max_initial_overlap"):
        dem.init([[0.0, 0.3]], R, params, dt=1e-3, meshes=_floor())
    with pytest.raises(ParameterError, match="angular_velocity"):
        _floor(angular_velocity=(0.0, 0.0, 1.0))
    with pytest.raises(ParameterError, match="P >= 3"):
        mesh.polyline_wall([[0.0, 0.0], [1.0, 0.0]], closed=True)
    with pytest.raises(ParameterError, match="polyline"):
        mesh.mesh_wall([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], [[0, 1, 2]])


def test_gradient_of_a_polyline_bounce_matches_finite_differences_float64():
    """d(height after a bounce on a tilted polyline)/d(normal_stiffness, normal_damping) in float64."""
    with precision("float64"):
        wall, normal = _tilted(np.deg2rad(15.0), segments=2)
        params = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=0.3, gravity=(0.0, -G))
        state = dem.init(np.array([[0.1, 0.0]]) + (R + 0.05) * normal, R, params, dt=5e-4, meshes=wall,
                         box=[6.0, 6.0], origin=[-3.0, -3.0])

        def height(k, beta):
            p = dataclasses.replace(params, normal_stiffness=k, normal_damping=beta)
            end, _ = jax.lax.scan(lambda s, _: (dem.step(s, p), None), state, None, length=225)
            return end.position[0] @ jnp.asarray(normal)

        k0, b0 = jnp.asarray(1e4), jnp.asarray(0.3)
        f = jax.jit(height)
        grad = jax.jit(jax.grad(height, argnums=(0, 1)))(k0, b0)
        h_k, h_b = 1.0, 1e-4
        fd_k = (f(k0 + h_k, b0) - f(k0 - h_k, b0)) / (2 * h_k)
        fd_b = (f(k0, b0 + h_b) - f(k0, b0 - h_b)) / (2 * h_b)
        assert float(grad[0]) == pytest.approx(float(fd_k), rel=1e-4)
        assert float(grad[1]) == pytest.approx(float(fd_b), rel=1e-4)
        assert abs(float(grad[0])) > 1e-8 and abs(float(grad[1])) > 1e-3  # measured 6.4e-8 and 0.02: both matter
