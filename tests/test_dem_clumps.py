"""Clumps (rigid multi-sphere bodies): mass properties, torque-free rotation, resting on a floor, gradients."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError, precision
from particlejax.core.runner import rollout, run
from particlejax.dem import clumps


def test_two_pebble_inertia_matches_the_analytic_value():
    """Two touching spheres (radius r, centres +-r on x): I_xx = 2 (2/5 m r^2), I_yy = I_zz = 2 (2/5 m r^2 + m r^2)."""
    r, rho = 0.5, 3.0
    m = rho * 4.0 / 3.0 * math.pi * r**3
    expect = np.diag([2 * 0.4 * m * r**2, 2 * (0.4 * m * r**2 + m * r**2), 2 * (0.4 * m * r**2 + m * r**2)])
    offsets = [[-r, 0, 0], [r, 0, 0]]
    exact = clumps.clump_properties(offsets, r, rho, method="pebbles")
    np.testing.assert_allclose(exact["inertia"], expect, rtol=1e-12, atol=1e-12)
    # voxel integration of the union: midpoint rule on 64 cells across, error ~ a percent at the surface
    voxel = clumps.clump_properties(offsets, r, rho, method="voxel", resolution=64)
    np.testing.assert_allclose(np.diag(voxel["inertia"]), np.diag(expect), rtol=1.5e-2)
    np.testing.assert_allclose(voxel["mass"], 2 * m, rtol=1e-2)
    np.testing.assert_allclose(voxel["centre"], 0.0, atol=1e-3)
    # 2D: two touching discs, I = 2 (1/2 m r^2 + m r^2)
    m2 = rho * math.pi * r**2
    disc = clumps.clump_properties([[-r, 0], [r, 0]], r, rho, method="voxel", resolution=128)
    np.testing.assert_allclose(disc["inertia"], 2 * (0.5 * m2 * r**2 + m2 * r**2), rtol=1e-2)


def test_overlapping_pebbles_are_integrated_over_their_union():
    """Two unit spheres at distance d: V = 2 V_s - V_lens, V_lens = pi (4 r + d)(2 r - d)^2 / 12; the pebble sum
    counts the lens twice."""
    r, d = 1.0, 1.0
    lens = math.pi * (4 * r + d) * (2 * r - d) ** 2 / 12.0
    union = 2 * 4.0 / 3.0 * math.pi * r**3 - lens
    props = clumps.clump_properties([[0, 0, 0], [d, 0, 0]], r, 1.0, resolution=64)
    np.testing.assert_allclose(props["volume"], union, rtol=1e-2)
    summed = clumps.clump_properties([[0, 0, 0], [d, 0, 0]], r, 1.0, method="pebbles")
    assert summed["volume"] > union + 0.9 * lens
    with pytest.raises(ParameterError, match="method must be"):
        clumps.clump_properties([[0, 0, 0]], r, method="exact")


def _free_clump(offsets, radii, omega, method="voxel"):
    contact = dem.LinearContact.create(normal_stiffness=1e4, friction=0.0, gravity=(0.0, 0.0, 0.0))
    state = clumps.init_clumps([[0.0, 0.0, 0.0]], offsets, radii, contact, dt=1e-3, angular_velocity=[omega],
                               method=method, resolution=32)
    return state, contact


def test_free_asymmetric_clump_conserves_angular_momentum_and_energy():
    with precision("float64"):
        state, contact = _free_clump([[0, 0, 0], [1.0, 0, 0], [0, 0.6, 0.2]], [0.5, 0.4, 0.3], [3.0, 2.0, -4.0])
        assert len(set(np.round(np.asarray(state.inertia[0]), 6))) == 3  # asymmetric top
        l0 = np.asarray(clumps.total_angular_momentum(state))
        e0 = float(clumps.kinetic_energy(state)["total"])
        energies, momenta = [], []
        s = state
        for _ in range(30):
            s = run(clumps.clump_step, s, contact, int(s.step_count) + 100, save_every=100, keep_frames=False).state
            energies.append(float(clumps.kinetic_energy(s)["total"]))
            momenta.append(np.asarray(clumps.total_angular_momentum(s)))
        # |L| and its direction: exact up to rounding (the splitting rotates the body, never L)
        np.testing.assert_allclose(np.array(momenta), np.broadcast_to(l0, (30, 3)), rtol=0, atol=1e-11 * np.linalg.norm(l0))
        # energy: symplectic, bounded O((omega dt)^2) error with omega dt ~ 5e-3, no drift
        np.testing.assert_allclose(energies, e0, rtol=1e-4)
        # the body really tumbles (otherwise the test above is trivial)
        assert not np.allclose(np.asarray(s.orientation), np.asarray(state.orientation), atol=0.1)
        # ... at the right rate: the body-frame angular momentum L_b = R^T L follows Euler's equations
        # dL_b/dt = L_b x I^-1 L_b (scipy, tight tolerances).  L and the energy above are conserved whatever rate
        # the rotor turns at: a rotor at twice or half the rate passed them.
        from scipy.integrate import solve_ivp

        inertia = np.asarray(state.inertia[0], float)
        body = lambda q: np.asarray(clumps._rotation(q, 3))[0].T @ np.reshape(l0, (-1, 3))[0]  # noqa: E731
        euler = solve_ivp(lambda t, lb: np.cross(lb, lb / inertia), (0.0, float(s.time)), body(state.orientation),
                          rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(body(s.orientation), euler.y[:, -1], rtol=0, atol=1e-4 * np.linalg.norm(l0))  # measured 6e-6


def test_symmetric_top_precesses_at_the_euler_rate():
    """Torque-free symmetric top: in the body frame omega_perp rotates at Omega = (I_a - I_p) / I_p omega_a."""
    with precision("float64"):
        r = 0.5
        state, contact = _free_clump([[-r, 0, 0], [r, 0, 0]], r, [2.0, 0.5, 0.3], method="pebbles")
        inertia = np.asarray(state.inertia[0])
        axial = int(np.argmin(inertia))  # the symmetry axis has the smallest moment
        perp = [a for a in range(3) if a != axial]
        np.testing.assert_allclose(inertia[perp[0]], inertia[perp[1]], rtol=1e-12)

        def body_omega(s):
            rot = np.asarray(clumps.quat_to_matrix(s.orientation))[0]
            return rot.T @ np.asarray(s.angular_momentum)[0] / inertia

        w0 = body_omega(state)
        steps, phases, s = 50, [], state
        for _ in range(40):
            s = run(clumps.clump_step, s, contact, int(s.step_count) + steps, save_every=steps, keep_frames=False).state
            w = body_omega(s)
            phases.append(math.atan2(w[perp[1]], w[perp[0]]))
        t = float(state.dt) * steps * np.arange(1, 41)
        phase = np.unwrap(np.array(phases)) - math.atan2(w0[perp[1]], w0[perp[0]])
        rate = np.polyfit(t, phase, 1)[0]
        expect = (inertia[axial] - inertia[perp[0]]) / inertia[perp[0]] * w0[axial]
        np.testing.assert_allclose(rate, expect, rtol=2e-3)  # O((Omega dt)^2) splitting error is ~1e-6
        np.testing.assert_allclose(body_omega(s)[axial], w0[axial], rtol=1e-7)  # pi_a is constant up to rounding


def test_dumbbell_dropped_on_the_floor_rests_on_both_pebbles():
    r, g, k = 0.05, 9.81, 1e5
    contact = dem.LinearContact.create(normal_stiffness=k, shear_stiffness=k / 2, friction=0.5, normal_damping=0.5,
                                       gravity=(0.0, 0.0, -g))
    floor = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    tilt = 0.3  # rad about y: the lower pebble lands first, then the body tips over onto the other one
    q = [math.cos(tilt / 2), 0.0, math.sin(tilt / 2), 0.0]
    state = clumps.init_clumps([[0.0, 0.0, 0.2]], [[-r, 0, 0], [r, 0, 0]], r, contact, dt=2e-4, density=2500.0,
                               orientation=[q], walls=floor, method="pebbles", box=[1.0, 1.0, 1.0],
                               origin=[-0.5, -0.5, -0.1])
    state = run(clumps.clump_step, state, contact, 3000, save_every=1000, keep_frames=False).state
    z = np.asarray(state.pebbles.position)[:, 2]
    m = float(state.mass[0])
    overlap = m * g / (2 * k)  # the weight shared by the two pebbles
    np.testing.assert_allclose(z, r - overlap, atol=0.05 * overlap)
    assert np.linalg.norm(np.asarray(state.velocity)) < 1e-3
    # the pebbles of one clump never see each other: no neighbour slot pairs them
    idx = np.asarray(state.pebbles.neighbors.idx)
    assert not np.any(idx[0] == 1) and not np.any(idx[1] == 0)


def _dumbbell_drop(r, contact, dt, **kw):
    tilt = 0.3  # rad about y: one pebble lands first, then the body tips onto the other one
    q = [math.cos(tilt / 2), 0.0, math.sin(tilt / 2), 0.0]
    return clumps.init_clumps([[0.013, -0.021, 0.12]], [[-r, 0, 0], [r, 0, 0]], r, contact, dt=dt, density=2500.0,
                              orientation=[q], method="pebbles", box=[1.0, 1.0, 1.0], origin=[-0.5, -0.5, -0.1], **kw)


@functools.partial(jax.jit, static_argnums=2)  # one compilation per scene structure (the dt runs share it)
def _clump_trajectory(state, contact, n):
    def body(s, _):
        s = clumps.clump_step(s, contact)
        return s, (s.pebbles.position, s.angular_momentum)
    return jax.lax.scan(body, state, None, length=n)


def test_one_pebble_clumps_get_the_sphere_time_step_shear_mode_included():
    """A one-pebble clump is a sphere: its estimate (single body on a floor, s = 1; two bodies, s = 2) equals
    ``dem.critical_time_step`` of the same spheres, whose limit here is the shear mode (k_s = k_n, rolling: 3.5 / m,
    shear dashpot).  The clump estimate used to bound the normal mode only, 4.3 times the sphere's step; at 0.45
    of that (accepted) the shear spring chattered and the sphere slid on at v0 instead of rolling at 5/7 v0."""
    from particlejax.dem.timestep import clump_critical_time_step

    r, g, k, v0 = 0.05, 9.81, 1e5, 0.01  # slow: the contact sticks within a step, the regime the bound is for
    floor = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    m = 2500.0 * 4.0 / 3.0 * math.pi * r**3
    box = dict(box=[1.0, 1.0, 1.0], origin=[-0.5, -0.5, -0.1])
    for damping, normal, shear in (("ratio", 0.0, 0.5), ("ratio", 0.3, 0.2), ("per_unit_mass", 20.0, 50.0)):
        contact = dem.LinearContact.create(normal_stiffness=k, shear_stiffness=k, friction=0.5, damping=damping,
                                           normal_damping=normal, shear_damping=shear, gravity=(0.0, 0.0, -g))
        for centres in ([[0.0, 0.0, r]], [[-0.2, 0.0, r], [0.2, 0.0, r]]):
            state = clumps.init_clumps(centres, [[0.0, 0.0, 0.0]], r, contact, dt=1e-6, density=2500.0, walls=floor,
                                       method="pebbles", rotation=True, **box)
            # clump_step's dashpots see half-step velocities: the sphere without the predictor is the twin
            spheres = dem.init(centres, [r] * len(centres), contact, dt=1e-6, density=2500.0, walls=floor,
                               rotation=True, predict_velocity=False)
            expect = float(dem.critical_time_step(spheres, contact))
            assert clump_critical_time_step(state, contact) == pytest.approx(expect, rel=1e-6), (damping, len(centres))

    contact = dem.LinearContact.create(normal_stiffness=k, shear_stiffness=k, friction=0.5, shear_damping=0.5,
                                       gravity=(0.0, 0.0, -g))

    def sliding(dt, **kw):
        return clumps.init_clumps([[0.0, 0.0, r - m * g / k]], [[0.0, 0.0, 0.0]], r, contact, dt=dt, density=2500.0,
                                  walls=floor, method="pebbles", rotation=True, velocity=[[v0, 0.0, 0.0]], **box, **kw)

    crit = clump_critical_time_step(sliding(1e-6), contact)
    normal_only = 2.0 / math.sqrt(k / m)  # the old estimate: undamped normal mode of one body on the floor
    assert normal_only > 4 * crit
    with pytest.raises(ParameterError, match="critical time step"):
        sliding(0.45 * normal_only)

    def final_speed(dt):
        state = sliding(dt, allow_unstable_dt=True)
        end, _ = _clump_trajectory(state, contact, 100)  # >= 0.07 s; rolling sets in after 2 v0 / (7 mu g) = 6e-4 s
        return float(end.velocity[0, 0])

    assert final_speed(0.45 * crit) == pytest.approx(5.0 / 7.0 * v0, rel=2e-3)  # measured 1e-3 (half-step dashpots)
    assert not final_speed(0.45 * normal_only) < 0.9 * v0  # the old accepted step: no rolling


def test_clump_dropped_on_a_tessellated_mesh_floor_equals_the_plane_drop():
    """A tilted dumbbell lands on one pebble, tips onto the other and slides/rolls over a 6x6-quad mesh floor (72
    triangles, both diagonals): the same trajectory as on the analytic plane wall to float32 round-off."""
    from particlejax.dem import mesh

    r, g, k = 0.05, 9.81, 1e5
    contact = dem.LinearContact.create(normal_stiffness=k, shear_stiffness=k / 2, friction=0.5, normal_damping=0.5,
                                       gravity=(0.0, 0.0, -g))
    floor = mesh.grid_mesh([-0.3, -0.3, 0.0], [0.3, 0.3, 0.0], (6, 6), alternate=True)
    on_mesh = _dumbbell_drop(r, contact, 2e-4, meshes=floor)
    on_plane = _dumbbell_drop(r, contact, 2e-4, walls=dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]]))
    assert on_mesh.pebbles.meshes.history is not None
    n = 1500
    end, (x_mesh, l_mesh) = _clump_trajectory(on_mesh, contact, n)
    _, (x_plane, l_plane) = _clump_trajectory(on_plane, contact, n)
    x_mesh, x_plane = np.asarray(x_mesh), np.asarray(x_plane)
    assert np.min(x_mesh[:, :, 2]) < r  # it landed (the check can fail)
    assert np.max(np.abs(x_mesh - x_plane)) < 1e-5  # float32 round-off on coordinates ~0.1
    assert np.max(np.abs(np.asarray(l_mesh) - np.asarray(l_plane))) < 1e-4 * np.max(np.abs(np.asarray(l_plane)))
    m = float(end.mass[0])
    np.testing.assert_allclose(x_mesh[-1, :, 2], r - m * g / (2 * k), atol=0.05 * m * g / (2 * k))  # rests on both
    assert int(jnp.sum(mesh.active_contact_count(end.pebbles))) == 2


def test_a_clump_run_refuses_params_the_state_would_ignore_or_cannot_step():
    """ClumpState had no check_params, so run(clump_step, ...) checked nothing: a friction of 0.8 on a state built
    without friction ran frictionless (bit-identical), and a stiffness of 1e9 ran until it blew up."""
    import dataclasses

    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, -9.81))
    state = clumps.init_clumps([[0.0, 0.0, 0.52]], [[-0.5, 0, 0], [0.5, 0, 0]], 0.5, contact, dt=1e-3, method="pebbles",
                               walls=dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]]), box=[4.0, 4.0, 4.0],
                               origin=[-2.0, -2.0, -1.0])
    for changed, match in ((dict(friction=np.float32(0.8)), r"friction = 0.8 in the parameters, but the state was built without friction"),
                           (dict(local_damping=np.float32(0.7)), r"local_damping = 0.7 .* built without local damping"),
                           (dict(normal_stiffness=np.float32(1e9)), r"with the parameters of this run: dt = 0.001 is at or above the clumps' critical time step")):
        with pytest.raises(ParameterError, match=match):
            run(clumps.clump_step, state, dataclasses.replace(contact, **changed), 10, save_every=10)
    state.check_params(contact)  # its own parameters pass
    lax = clumps.init_clumps([[0.0, 0.0, 0.52]], [[-0.5, 0, 0], [0.5, 0, 0]], 0.5, contact, dt=1e-3, method="pebbles",
                             walls=dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]]), box=[4.0, 4.0, 4.0],
                             origin=[-2.0, -2.0, -1.0], allow_unstable_dt=True)
    lax.check_params(dataclasses.replace(contact, normal_stiffness=np.float32(1e9)))  # as init_clumps was told


def test_clump_time_step_refuses_unstable_dt_and_is_conservative():
    """The clump estimate (timestep.clump_critical_time_step) for an undamped dumbbell resting on a floor: refused
    at and above it (and above half of it, linear law); a run at 0.95 of it is stable, one at twice it blows up
    (its exact limit: the vertical mode 2 / sqrt(2 k / M), 1.31 times the estimate for this body)."""
    from particlejax.dem.timestep import clump_critical_time_step

    r, g, k = 0.05, 9.81, 1e5
    contact = dem.LinearContact.create(normal_stiffness=k, gravity=(0.0, 0.0, -g))
    floor = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    m = 2500.0 * 4.0 / 3.0 * math.pi * r**3
    settle = 2 * m * g / (2 * k)

    def resting(dt, **kw):
        return clumps.init_clumps([[0.0, 0.0, r - 1.2 * settle]], [[-r, 0, 0], [r, 0, 0]], r, contact, dt=dt,
                                  density=2500.0, walls=floor, method="pebbles", box=[1.0, 1.0, 1.0],
                                  origin=[-0.5, -0.5, -0.1], rotation=True, **kw)

    crit = clump_critical_time_step(resting(1e-5), contact)
    inertia_y = 2 * (0.4 * m * r**2 + m * r**2)
    expect = 2.0 / math.sqrt(k * (2.0 / (2 * m) + 2.0 * r**2 / inertia_y))  # s = 1, two pebbles, undamped
    assert crit == pytest.approx(expect, rel=1e-6)
    with pytest.raises(ParameterError, match=f"critical time step {crit:.4g}"):
        resting(1.01 * crit)
    with pytest.raises(ParameterError, match="creates energy"):
        resting(0.7 * crit)
    resting(0.45 * crit)  # accepted

    def excursion(dt):
        state = resting(dt, allow_unstable_dt=True)
        _, (x, _) = _clump_trajectory(state, contact, 400)
        return float(np.max(np.abs(np.asarray(x)[:, :, 2] - (r - settle))))

    assert excursion(0.95 * crit) < 0.5 * settle  # oscillates about rest with its initial 0.2 settle amplitude
    assert not excursion(2.0 * crit) < 10 * settle  # grows without bound (or NaN)


def test_bad_orientation_is_refused():
    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, 0.0))
    with pytest.raises(ParameterError, match="unit quaternions"):
        clumps.init_clumps([[0.0, 0.0, 0.0]], [[0, 0, 0], [1, 0, 0]], 0.5, contact, dt=1e-3, orientation=[[1.0, 1.0, 0, 0]])


def test_gradient_of_the_rebound_height_matches_finite_differences():
    """2D two-disc clump bouncing on a floor: d(height after 400 steps)/d(normal stiffness), float64."""
    with precision("float64"):
        r = 0.05
        base = dem.LinearContact.create(normal_stiffness=2e4, shear_stiffness=1e4, friction=0.3, normal_damping=0.2,
                                        gravity=(0.0, -9.81))
        floor = dem.make_walls([[0.0, 0.0]], [[0.0, 1.0]])
        state = clumps.init_clumps([[0.0, 0.07]], [[-r, 0], [r, 0]], r, base, dt=5e-5, density=1000.0, orientation=0.2,
                                   velocity=[[0.0, -1.0]], walls=floor, method="pebbles", box=[1.0, 1.0], origin=[-0.5, -0.1])

        @jax.jit  # one program for the value, one for the gradient
        def height(k):
            params = dataclasses_replace(base, normal_stiffness=k)
            out = rollout(clumps.clump_step, state, params, 400, save_every=400)
            return out.state.position[0, 1] + 0.1 * out.state.orientation[0]

        k0 = 2e4
        grad = float(jax.jit(jax.grad(height))(jnp.asarray(k0)))
        h = 1e-4 * k0
        fd = (float(height(jnp.asarray(k0 + h))) - float(height(jnp.asarray(k0 - h)))) / (2 * h)
        assert abs(grad) > 0
        np.testing.assert_allclose(grad, fd, rtol=1e-4)


def dataclasses_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


# -- several templates in one state --------------------------------------------

_TRIMER = ([[-0.05, 0.0, 0.0], [0.0, 0.0, 0.0], [0.03, 0.04, 0.0]], [0.04, 0.05, 0.03])  # bent, overlapping pebbles
_SPHERE = ([[0.0, 0.0, 0.0]], [0.05])


def _floor_drop(centres, templates, template, orientation, n=800):
    contact = dem.LinearContact.create(normal_stiffness=1e5, shear_stiffness=5e4, friction=0.5, normal_damping=0.5,
                                       gravity=(0.0, 0.0, -9.81))
    offsets = [t[0] for t in templates]
    radii = [t[1] for t in templates]
    state = clumps.init_clumps(centres, offsets, radii, contact, dt=2e-4, density=2500.0, orientation=orientation,
                               template=template, method="pebbles", walls=dem.make_walls([[0, 0, 0]], [[0, 0, 1]]),
                               box=[1.0, 1.0, 1.0], origin=[-0.5, -0.5, -0.1])
    end, (x, ang) = _clump_trajectory(state, contact, n)
    return state, end, np.asarray(x), np.asarray(ang)


def test_several_templates_in_one_state_move_as_each_clump_alone():
    """A bent trimer and a sphere (a one-pebble template) dropped tilted on a frictional floor, apart, in one state:
    each clump's mass, inertia and trajectory equal those of the same clump in a state of its own template (float32
    round-off), and the sphere's inertia is 2/5 m r^2."""
    tilt = [math.cos(0.2), 0.0, math.sin(0.2), 0.0]
    centres = [[-0.2, 0.0, 0.08], [0.2, 0.1, 0.07]]
    mixed, end, x, ang = _floor_drop(centres, [_SPHERE, _TRIMER], [1, 0], [tilt, tilt])
    np.testing.assert_array_equal(np.asarray(mixed.body), [0, 0, 0, 1])
    np.testing.assert_allclose(np.asarray(mixed.pebbles.radius), [0.04, 0.05, 0.03, 0.05])
    m_sphere = 2500.0 * 4.0 / 3.0 * math.pi * 0.05**3
    np.testing.assert_allclose(float(mixed.mass[1]), m_sphere, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mixed.inertia[1]), 0.4 * m_sphere * 0.05**2, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mixed.pebbles.mass), float(mixed.mass[0]) * np.array([1, 1, 1, 0]) +
                               m_sphere * np.array([0, 0, 0, 1]), rtol=1e-6)  # each pebble's dashpot mass: its clump's
    assert np.min(x[:, :3, 2] - np.array(_TRIMER[1])) < 0 and np.min(x[:, 3, 2]) < 0.05  # both landed
    assert np.abs(ang[-1, 0]).max() > 1e-3 * np.abs(ang).max()  # ... and the trimer tipped over: not a trivial check
    for k, (template, pebbles) in enumerate([(_TRIMER, slice(0, 3)), (_SPHERE, slice(3, 4))]):
        alone, _, x_alone, ang_alone = _floor_drop([centres[k]], [template], None, [tilt])
        np.testing.assert_allclose(float(alone.mass[0]), float(mixed.mass[k]), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(alone.inertia[0]), np.asarray(mixed.inertia[k]), rtol=1e-12)
        assert np.max(np.abs(x[:, pebbles] - x_alone)) < 1e-5  # coordinates ~0.1: float32 round-off
        assert np.max(np.abs(ang[:, k] - ang_alone[:, 0])) < 1e-4 * np.max(np.abs(ang_alone)) + 1e-12


def test_collision_of_clumps_of_different_templates_conserves_momentum_and_energy():
    """An off-centre elastic hit of a sphere on a dumbbell in free space (no gravity, friction or damping): total
    linear and angular momentum are conserved to float64 round-off, kinetic energy to the leapfrog's O(dt^2), and the
    dumbbell is set spinning (the hit happened)."""
    with precision("float64"):
        r = 0.05
        contact = dem.LinearContact.create(normal_stiffness=1e5, friction=0.0, gravity=(0.0, 0.0, 0.0))
        state = clumps.init_clumps([[0.0, 0.0, 0.0], [-0.3, 0.04, 0.0]], [[[-r, 0, 0], [r, 0, 0]], [[0, 0, 0]]],
                                   r, contact, dt=5e-5, density=2500.0, template=[0, 1], method="pebbles",
                                   velocity=[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]], box=[2.0, 2.0, 2.0],
                                   origin=[-1.0, -1.0, -1.0])
        assert float(state.mass[0]) == pytest.approx(2 * float(state.mass[1]), rel=1e-12)
        p0 = np.asarray(jnp.sum(state.mass[:, None] * state.velocity, axis=0))
        l0 = np.asarray(clumps.total_angular_momentum(state))
        e0 = float(clumps.kinetic_energy(state)["total"])
        end = run(clumps.clump_step, state, contact, 2000, save_every=2000, keep_frames=False).state
        p1 = np.asarray(jnp.sum(end.mass[:, None] * end.velocity, axis=0))
        np.testing.assert_allclose(p1, p0, atol=1e-12 * np.abs(p0).max())
        np.testing.assert_allclose(np.asarray(clumps.total_angular_momentum(end)), l0, atol=1e-12 * np.abs(l0).max())
        np.testing.assert_allclose(float(clumps.kinetic_energy(end)["total"]), e0, rtol=1e-3)
        spin = np.asarray(clumps.angular_velocity(end))[0]
        assert abs(spin[2]) > 1.0  # rad/s: the off-centre hit turned the dumbbell about z
        gap = np.linalg.norm(np.asarray(end.pebbles.position)[2] - np.asarray(end.pebbles.position)[:2], axis=1)
        assert gap.min() > 2 * r  # separated again, so the energy above is all kinetic


def test_bad_templates_are_refused():
    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, 0.0))
    two = [[[-0.5, 0, 0], [0.5, 0, 0]], [[0, 0, 0]]]
    centres = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]
    with pytest.raises(ParameterError, match=r"0 <= template < 2"):
        clumps.init_clumps(centres, two, 0.5, contact, dt=1e-3, template=[0, 2], box=[8, 8, 8], origin=[-4, -4, -4])
    with pytest.raises(ParameterError, match=r"template must be \(2,\) integers"):
        clumps.init_clumps(centres, two, 0.5, contact, dt=1e-3, template=[0.0, 1.0], box=[8, 8, 8], origin=[-4, -4, -4])
    with pytest.raises(ParameterError, match="one entry per template"):
        clumps.init_clumps(centres, two, [0.5], contact, dt=1e-3, template=[0, 1], box=[8, 8, 8], origin=[-4, -4, -4])
    with pytest.raises(ParameterError, match=r"template_radii\[0\] must be one radius or 2"):
        clumps.init_clumps(centres, two, [[0.5, 0.5, 0.5], 0.5], contact, dt=1e-3, template=[0, 1])
    with pytest.raises(ParameterError, match=r"template_offsets\[1\] must be \(P, 3\)"):
        clumps.init_clumps(centres, [two[0], [[0, 0]]], 0.5, contact, dt=1e-3, template=[0, 1])
    with pytest.raises(ParameterError, match="template_radii.* must be > 0"):
        clumps.init_clumps(centres, two, [0.5, -0.1], contact, dt=1e-3, template=[0, 1])
    # an array is read as the list of the same numbers (it was broadcast to each template's pebbles instead)
    dimers = [[[-0.5, 0, 0], [0.5, 0, 0]], [[-0.5, 0, 0], [0.5, 0, 0]]]
    kw = dict(dt=1e-4, template=[0, 1], box=[8, 8, 8], origin=[-4, -4, -4])
    from_list = clumps.init_clumps(centres, dimers, [0.3, 0.2], contact, **kw)
    from_array = clumps.init_clumps(centres, dimers, np.array([0.3, 0.2]), contact, **kw)
    np.testing.assert_array_equal(np.asarray(from_array.pebbles.radius), np.asarray(from_list.pebbles.radius))
    np.testing.assert_allclose(np.asarray(from_list.pebbles.radius), [0.3, 0.3, 0.2, 0.2], rtol=1e-7)
    with pytest.raises(ParameterError, match="one entry per template"):
        clumps.init_clumps(centres, dimers, np.array([0.3, 0.2, 0.1]), contact, **kw)



def test_malformed_clump_arrays_are_refused_naming_them():
    """Shapes and non-finite values: numpy's reshape, broadcast and int(nan) errors (or NaN masses) before."""
    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, 0.0))
    dumbbell = [[-0.5, 0, 0], [0.5, 0, 0]]
    centres = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]
    kw = dict(dt=1e-3, box=[8, 8, 8], origin=[-4, -4, -4])
    cases = [
        (dict(template_offsets=[[-0.5, 0, 0], [np.nan, 0, 0]]), r"template_offsets must be finite; row 1 is \[nan, 0.0, 0.0\]"),
        (dict(position=[[0.0, 0.0, 0.0], [np.inf, 0.0, 0.0]]), r"position must be finite; row 1"),
        (dict(position=np.zeros((2, 4))), r"position must have shape \(C, 2\) or \(C, 3\)"),
        (dict(orientation=[[1.0, 0, 0, 0]]), r"orientation must have shape \(2, 4\) \(one unit quaternion.*got shape \(1, 4\)"),
        (dict(velocity=[[1.0, 0.0]]), r"velocity must have shape \(2, 3\) \(one velocity per clump\); got shape \(1, 2\)"),
        (dict(velocity=[[np.nan, 0, 0], [0, 0, 0]]), r"velocity must be finite; row 0"),
        (dict(angular_velocity=[0.0, 1.0]), r"angular_velocity must have shape \(2, 3\)"),
    ]
    for change, message in cases:
        args = dict(position=centres, template_offsets=dumbbell)
        args.update(change)
        with pytest.raises(ParameterError, match=message):
            clumps.init_clumps(args.pop("position"), args.pop("template_offsets"), 0.25, contact, **args, **kw)
    with pytest.raises(ParameterError, match=r"orientation must have shape \(2,\) \(one angle or one per clump\)"):
        clumps.init_clumps([[0.0, 0.0], [3.0, 0.0]], [[-0.5, 0], [0.5, 0]], 0.25, dem.LinearContact.create(
            normal_stiffness=1e4, gravity=(0.0, 0.0)), dt=1e-3, orientation=[0.1, 0.2, 0.3], box=[8, 8], origin=[-4, -4])
    with pytest.raises(ParameterError, match=r"offsets must be finite; row 0 is \[nan, 0.0\]"):
        clumps.clump_properties([[np.nan, 0.0], [1.0, 0.0]], 0.5)
    with pytest.raises(ParameterError, match=r"radii must have shape \(2,\) \(one radius or one per pebble\); got shape \(3,\)"):
        clumps.clump_properties([[0.0, 0.0], [1.0, 0.0]], [0.5, 0.5, 0.5])


# -- servo walls and bonds in clump_step ------------------------------------------


def _servo_box(n_side=5, r=0.5):
    spacing = 2.6 * 2 * r  # a loose lattice: the servo has to compact it
    centres = np.array([[(i + 0.5) * spacing, (j + 0.5) * spacing * 0.6] for j in range(n_side) for i in range(n_side)])
    angles = np.random.default_rng(0).uniform(0.0, np.pi, len(centres))
    contact = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, friction=0.3, normal_damping=0.3,
                                       local_damping=0.5, gravity=(0.0, 0.0))
    walls = dem.box_walls([0.0, 0.0], [n_side * spacing, n_side * spacing * 0.6])
    return centres, angles, contact, walls


def test_servo_walls_compact_a_clump_sample_to_the_target_stress():
    """Dimers and discs (two templates) in a loose 2D box under an isotropic servo (frictionless walls, no gravity):
    every wall reaches the target within 0.5% and the sample comes to rest, so the two walls of each axis carry the
    same load (the assembly's force balance); the box shrank by a third (the servo did the compaction)."""
    r, target = 0.5, 100.0
    centres, angles, contact, walls = _servo_box(r=r)
    state = clumps.init_clumps(centres, [[[-0.6 * r, 0], [0.6 * r, 0]], [[0.0, 0.0]]], r, contact, dt=2e-3,
                               orientation=angles, template=np.arange(len(centres)) % 2, walls=walls, local_damping=True,
                               wall_friction=False, method="pebbles")
    state = clumps.add_servo(state, contact, target, relaxation=0.5)
    extent0 = np.asarray(dem.servo.box_extent(state.pebbles.walls, state.pebbles.servo))
    end = run(clumps.clump_step, state, contact, 4000, save_every=4000, keep_frames=False).state
    stress = np.asarray(end.pebbles.servo.stress)
    np.testing.assert_allclose(stress, target, rtol=5e-3)
    np.testing.assert_allclose(stress[[0, 2]], stress[[1, 3]], rtol=1e-3)  # lower/upper wall of x, y (box_walls order)
    assert np.abs(np.asarray(end.velocity)).max() < 1e-2 * 0.05 * r / 2e-3  # 1% of the servo's speed cap
    extent = np.asarray(dem.servo.box_extent(end.pebbles.walls, end.pebbles.servo))
    assert np.all(extent < 0.7 * extent0)
    # Love-Weber: in static equilibrium without body forces the average stress is the boundary traction (2%, as for
    # spheres in tests/test_dem_analysis_servo.py); branch vectors between the bodies' centres of mass
    from particlejax.dem import analysis

    wall_stress = np.array([stress[:2].mean(), stress[2:].mean()])
    np.testing.assert_allclose(np.diag(analysis.love_weber_stress(end, contact)), wall_stress, rtol=2e-2)
    # the pebbles' own centres leave out the clumps' internal forces: far off here
    pebble_centred = np.diag(analysis.love_weber_stress(end.pebbles, contact))
    assert np.max(np.abs(pebble_centred / wall_stress - 1.0)) > 0.05


def test_one_pebble_clumps_under_a_servo_follow_dem_step():
    """Discs as one-pebble clumps and the same discs in the plain dem.step, both in a servo box: the same wall
    stresses and positions (float32 round-off), so clump_step's servo and walls are those of dem.step."""
    r = 0.5
    centres, angles, contact, walls = _servo_box(n_side=4, r=r)
    kw = dict(walls=walls, local_damping=True, wall_friction=False)
    as_clumps = clumps.init_clumps(centres, [[0.0, 0.0]], r, contact, dt=2e-3, method="pebbles", **kw)
    as_clumps = clumps.add_servo(as_clumps, contact, 100.0, relaxation=0.5)
    plain = dem.init(centres, np.full(len(centres), r), contact, dt=2e-3, rotation=True, **kw)
    plain = dem.servo.add_servo(plain, contact, 100.0, relaxation=0.5)
    np.testing.assert_allclose(float(as_clumps.inertia[0]), float(plain.inertia[0]), rtol=1e-6)
    a = run(clumps.clump_step, as_clumps, contact, 1500, save_every=1500, keep_frames=False).state
    b = run(dem.step, plain, contact, 1500, save_every=1500, keep_frames=False).state
    np.testing.assert_allclose(np.asarray(a.pebbles.servo.stress), np.asarray(b.servo.stress), rtol=1e-4)
    assert np.max(np.abs(np.asarray(a.pebbles.position) - np.asarray(b.position))) < 1e-5 * 10  # box ~5-10
    assert float(np.asarray(b.servo.stress).min()) > 50.0  # the sample was loaded (not a comparison of two rests)


def test_fixed_pebbles_are_refused():
    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, 0.0))
    with pytest.raises(ParameterError, match="init_clumps does not take 'fixed'"):
        clumps.init_clumps([[0.0, 0.0, 0.0]], [[0, 0, 0], [1, 0, 0]], 0.5, contact, dt=1e-3, fixed=[True, True])


def test_bond_between_one_pebble_clumps_breaks_at_the_step_dem_step_gives():
    """Two discs bonded (parallel bond) and flying apart, as one-pebble clumps and in dem.step: the bond breaks in
    tension at the same step, which clump_step stamps on it, and the discs separate alike afterwards."""
    r = 0.5
    contact = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, gravity=(0.0, 0.0))
    bond = dem.ParallelBond.create(normal_stiffness=1e6, shear_stiffness=4e5, tensile_strength=1e3, shear_strength=1.5e3)
    params = dem.DEMParams(contact, bond=bond)
    x = [[0.0, 0.0], [2 * r, 0.0]]
    v = [[-1.5, 0.0], [1.5, 0.0]]  # kinetic energy of the pair above the bond's elastic energy at its strength
    kw = dict(box=[6.0, 6.0], origin=[-3.0, -3.0])
    as_clumps = clumps.init_clumps(x, [[0.0, 0.0]], r, params, dt=1e-5, velocity=v, method="pebbles", **kw)
    as_clumps = dataclasses_replace(as_clumps, pebbles=dem.bond_contacts(as_clumps.pebbles, params, gap=0.0))
    plain = dem.bond_contacts(dem.init(x, r, params, dt=1e-5, velocity=v, rotation=True, **kw), params, gap=0.0)
    a = run(clumps.clump_step, as_clumps, params, 200, save_every=200, keep_frames=False).state
    b = run(dem.step, plain, params, 200, save_every=200, keep_frames=False).state
    assert int(b.bonds.broken_mode[0]) == 1 and int(b.bonds.broken_step[0]) > 0  # tensile, during the run
    assert int(a.pebbles.bonds.broken_mode[0]) == 1
    assert int(a.pebbles.bonds.broken_step[0]) == int(b.bonds.broken_step[0])
    np.testing.assert_allclose(np.asarray(a.pebbles.position), np.asarray(b.position), atol=1e-6)


def test_porosity_of_a_clump_sample_counts_the_union_of_its_pebbles():
    """Two dimers of overlapping discs (r = 0.5, centres 0.6 apart) in a 4 x 4 box: each clump's area is the union
    2 pi r^2 - lens, lens = 2 r^2 acos(d / 2r) - (d / 2) sqrt(4 r^2 - d^2) (voxel integration, 1%); the porosity uses
    it, where the pebbles' own porosity counts the lens twice."""
    from particlejax.dem import analysis

    r, d = 0.5, 0.6
    lens = 2 * r**2 * math.acos(d / (2 * r)) - 0.5 * d * math.sqrt(4 * r**2 - d**2)
    union = 2 * math.pi * r**2 - lens
    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0))
    state = clumps.init_clumps([[1.0, 1.0], [3.0, 3.0]], [[-d / 2, 0.0], [d / 2, 0.0]], r, contact, dt=1e-3,
                               walls=dem.box_walls([0.0, 0.0], [4.0, 4.0]), resolution=128)
    np.testing.assert_allclose(np.asarray(state.volume), union, rtol=1e-2)
    np.testing.assert_allclose(analysis.porosity(state), 1.0 - 2 * union / 16.0, rtol=1e-2)
    np.testing.assert_allclose(analysis.porosity(state.pebbles), 1.0 - 4 * math.pi * r**2 / 16.0, rtol=1e-6)


def test_voxel_mass_properties_are_centred_and_refuse_a_grid_too_coarse():
    """The voxel grid was anchored at the lower corner of the bounding box, so a symmetric dimer (pebbles r = 0.5 at
    x = +-2) got its centre ~h/2 off the axis and unequal transverse moments at resolution 16; a pebble too small to
    hold a voxel gave zero mass and a NaN centre (reported later as a non-finite position); 8.7 was truncated."""
    offsets, radii = np.array([[-2.0, 0.0, 0.0], [2.0, 0.0, 0.0]]), np.array([0.5, 0.5])
    props = clumps.clump_properties(offsets, radii, resolution=16)
    np.testing.assert_allclose(props["centre"], 0.0, atol=1e-12)
    principal = np.sort(props["principal"])
    assert principal[2] == pytest.approx(principal[1], rel=1e-12)
    exact = clumps.clump_properties(offsets, radii, method="pebbles")  # no overlap: the pebble sum is exact
    assert props["mass"] == pytest.approx(exact["mass"], rel=0.2)
    assert clumps.clump_properties(offsets, radii, resolution=128)["mass"] == pytest.approx(exact["mass"], rel=0.01)
    with pytest.raises(ParameterError, match=r"resolution must be larger: pebble 0 \(radius 0\.01\) holds no voxel"):
        clumps.clump_properties([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]], [0.01, 0.5])  # cells 0.039 wide
    with pytest.raises(ParameterError, match=r"resolution must be an integer"):
        clumps.clump_properties(offsets, radii, resolution=8.7)


def test_clump_time_step_bounds_the_rolling_spring_like_the_sphere():
    """clump_critical_time_step had no rolling-spring limit (dem.critical_time_step has one): with f_r = 20 a
    one-pebble clump got the contact modes' step, 2.6 times the sphere's 2 / omega_r (omega_r^2 = f_r k_s R^2 / I)."""
    from particlejax.dem.timestep import clump_critical_time_step

    r, k = 0.05, 1e5
    floor = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    contact = dem.LinearContact.create(normal_stiffness=k, shear_stiffness=k, friction=0.5, gravity=(0.0, 0.0, -9.81))
    params = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.5, 20.0))
    state = clumps.init_clumps([[0.0, 0.0, r]], [[0.0, 0.0, 0.0]], r, params, dt=1e-6, density=2500.0, walls=floor,
                               method="pebbles", rotation=True, box=[1.0, 1.0, 1.0], origin=[-0.5, -0.5, -0.1])
    sphere = dem.init([[0.0, 0.0, r]], r, params, dt=1e-6, density=2500.0, walls=floor, rotation=True)
    m = 2500.0 * 4.0 / 3.0 * math.pi * r**3
    rolling_limit = 2.0 / math.sqrt(20.0 * k * r**2 / (0.4 * m * r**2))
    assert float(dem.critical_time_step(sphere, params)) == pytest.approx(rolling_limit, rel=1e-6)  # float32 state
    assert clump_critical_time_step(state, params) == pytest.approx(rolling_limit, rel=1e-6)
    assert clump_critical_time_step(state, contact) > 2 * rolling_limit  # the contact modes alone


def test_clumps_refuse_the_native_backend():
    """init_clumps passed backend="native" on to the pebbles while clump_step never calls the kernel: the request was
    dropped silently (0 kernel calls in 200 steps).  A state switched by hand is refused by clump_step too."""
    import dataclasses

    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, 0.0))
    with pytest.raises(ParameterError, match=r"backend='native' \(the fused C\+\+ DEM step\) does not support: clumps"):
        clumps.init_clumps([[0.0, 0.0, 0.0]], [[-0.5, 0, 0], [0.5, 0, 0]], 0.5, contact, dt=1e-3, backend="native")
    state = clumps.init_clumps([[0.0, 0.0, 0.0]], [[-0.5, 0, 0], [0.5, 0, 0]], 0.5, contact, dt=1e-3)
    peb = dataclasses.replace(state.pebbles, config=dataclasses.replace(state.pebbles.config, backend="native"))
    with pytest.raises(ParameterError, match=r"does not support: clumps"):
        clumps.clump_step(dataclasses.replace(state, pebbles=peb), contact)
