"""DEM at the extremes: each case works to a stated accuracy or fails with an error naming the cause and a remedy.

Compile budget: states of one structure (same config, capacities, grid) share one
compiled program (``init`` reuses its displacement functions), so sweeps over
stiffness, damping, friction or dt cost one compilation each.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError, SimulationError, precision
from particlejax.core.runner import run
from particlejax.dem.generate import radii_lognormal
from particlejax.dem.verification import _hertz_reference

RADIUS, DENSITY = 1e-3, 2500.0  # 1 mm glass-like spheres
MASS = DENSITY * 4.0 / 3.0 * math.pi * RADIUS**3


@functools.partial(jax.jit, static_argnums=2)
def _trajectory(state, params, n_steps):
    """n steps of ``dem.step``; returns the final state and the positions and velocities after every step."""

    def body(s, _):
        s = dem.step(s, params)
        return s, (s.position, s.velocity)

    return jax.lax.scan(body, state, None, length=n_steps)


def _pair(params, dt, velocity, gap=0.0, **kwargs):
    """Two spheres on the x axis, one fixed domain (so that every pair state has the same structure)."""
    box = [8 * RADIUS, 4 * RADIUS, 4 * RADIUS]
    origin = [-3 * RADIUS, -2 * RADIUS, -2 * RADIUS]
    position = [[0.0, 0.0, 0.0], [2 * RADIUS + gap, 0.0, 0.0]]
    return dem.init(position, RADIUS, params, dt=dt, density=DENSITY, velocity=[[velocity / 2, 0, 0], [-velocity / 2, 0, 0]],
                    box=box, origin=origin, **kwargs)


def _pair_critical_dt(params):
    return float(dem.critical_time_step(_pair(params, 1e-30, 0.0, gap=RADIUS), params))


PAIR_STEPS = 150  # one compiled program for every two-sphere run below


def _collide(params, fraction, velocity):
    """Head-on collision at dt = fraction * critical: (restitution, contact time, final state, positions)."""
    dt = fraction * _pair_critical_dt(params)
    state = _pair(params, dt, velocity, gap=2.0 * velocity * dt)
    final, (x, v) = _trajectory(state, params, PAIR_STEPS)
    x = np.asarray(x, float)[:, :, 0]
    in_contact = (x[:, 1] - x[:, 0]) < 2 * RADIUS
    assert not in_contact[-1], "still in contact: run longer"
    v = np.asarray(final.velocity, float)[:, 0]
    return (v[1] - v[0]) / velocity, float(in_contact.sum()) * dt, final, x


def _linear_reference(k, zeta):
    omega_d = math.sqrt(k / (0.5 * MASS)) * math.sqrt(1.0 - zeta**2)
    return math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta**2)), math.pi / omega_d


def test_stiffness_over_six_decades_keeps_restitution_and_contact_time():
    """k_n = 1e6 ... 1e12 N/m at dt = 0.02 of the critical step (145 steps per contact), zeta = 0.3.

    Tolerances: restitution 1.5% (the dashpot switching on and off mid-step leaves an
    O(zeta omega dt) = 0.9% impulse), contact time 1.5% (one step is 0.9%).  The impact
    velocity gives a peak overlap of 1% of the radius, so float32 resolves it at every
    stiffness and the scheme is scale-free: the four runs agree to 1e-4.
    """
    zeta = 0.3
    results = []
    for k in (1e6, 1e8, 1e10, 1e12):
        params = dem.LinearContact.create(normal_stiffness=k, normal_damping=zeta)
        velocity = 0.01 * RADIUS * math.sqrt(k / (0.5 * MASS))  # peak overlap ~ 1% of R
        e, duration, final, _ = _collide(params, 0.02, velocity)
        e_ref, t_ref = _linear_reference(k, zeta)
        assert abs(e / e_ref - 1) < 1.5e-2, (k, e, e_ref)
        assert abs(duration / t_ref - 1) < 1.5e-2, (k, duration, t_ref)
        assert bool(jnp.all(jnp.isfinite(final.velocity)))
        results.append(e)
    np.testing.assert_allclose(results, results[0], rtol=1e-4)


def test_stiffness_at_a_fixed_physical_velocity_in_float64():
    """At 1 m/s the peak overlap falls from 2e-3 R (k = 1e6) to 2e-6 R (k = 1e12): float64 keeps 1.5%.

    (float32 does not: per-step displacements of 1e-8 R round on a coordinate grid of
    1e-7 R -- measured 16% restitution error at k = 1e12; see docs/dem.md.)
    """
    zeta = 0.3
    with precision("float64"):
        for k in (1e6, 1e12):
            params = dem.LinearContact.create(normal_stiffness=k, normal_damping=zeta)
            e, duration, _, _ = _collide(params, 0.02, 1.0)
            e_ref, t_ref = _linear_reference(k, zeta)
            assert abs(e / e_ref - 1) < 1.5e-2, (k, e, e_ref)
            assert abs(duration / t_ref - 1) < 1.5e-2, (k, duration, t_ref)


def test_critical_damping_gives_no_rebound_and_no_nan():
    """beta_n = 1: overlap u = v t exp(-omega t) decays without rebound; after 8 contact times the pair is at rest."""
    params = dem.LinearContact.create(normal_stiffness=1e6, normal_damping=1.0)
    omega = math.sqrt(1e6 / (0.5 * MASS))
    velocity = 0.01 * RADIUS * omega
    dt = 0.02 * _pair_critical_dt(params)
    state = _pair(params, dt, velocity, gap=2.0 * velocity * dt)
    separation_speed = []
    for _ in range(8):  # 1200 steps = 11 / omega, in chunks of the shared program
        state, (x, v) = _trajectory(state, params, PAIR_STEPS)
        v = np.asarray(v, float)[:, :, 0]
        separation_speed.append(np.max(v[:, 1] - v[:, 0]))
    assert bool(jnp.all(jnp.isfinite(state.position))) and bool(jnp.all(jnp.isfinite(state.velocity)))
    # Critically damped: the relative velocity never exceeds the exact solution's peak
    # separation speed v exp(-2) (at t = 2/omega), 13.5% of the impact speed.
    assert max(separation_speed) < 0.15 * velocity
    final = np.asarray(state.velocity, float)[:, 0]
    assert abs(final[1] - final[0]) < 1e-3 * velocity  # no rebound: at rest after 11 / omega
    gap = float(state.position[1, 0] - state.position[0, 0]) - 2 * RADIUS
    assert abs(gap) < 1e-4 * RADIUS  # just touching (exact: u = v t e^{-omega t} -> 20 e^-20 v / omega)


def _wall_impact(params, radius, vt_over_vn, fraction=0.02):
    walls = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    mass = DENSITY * 4.0 / 3.0 * math.pi * radius**3
    omega = math.sqrt(float(params.normal_stiffness) / mass)
    vn = 1e-3 * radius * omega  # peak overlap 0.1% of R: the arm R - u/2 is R to 0.05%
    box, origin = [4 * radius] * 3, [-2 * radius, -2 * radius, 0.0]
    probe = dem.init([[0.0, 0.0, 2 * radius]], radius, params, dt=1e-30, density=DENSITY, walls=walls, box=box, origin=origin)
    dt = fraction * float(dem.critical_time_step(probe, params))
    gap = 2.0 * vn * dt
    state = dem.init([[0.0, 0.0, radius + gap]], radius, params, dt=dt, density=DENSITY, walls=walls, box=box, origin=origin,
                     velocity=[[vt_over_vn * vn, 0.0, -vn]])
    n = int(math.ceil((math.pi / omega + 2 * gap / vn) / dt / 50.0)) * 50
    final, _ = _trajectory(state, params, n)
    return final, vn


def test_frictionless_oblique_impact_keeps_tangential_velocity():
    """mu = 0 with a shear spring: no shear history or rotation is traced, v_t is unchanged (exact)."""
    params = dem.LinearContact.create(normal_stiffness=1e6, shear_stiffness=2.0 / 7.0 * 1e6, friction=0.0)
    final, vn = _wall_impact(params, RADIUS, 2.0)
    assert final.shear is None and final.wall_shear is None and final.angular_velocity is None
    v = np.asarray(final.velocity, float)[0]
    np.testing.assert_allclose(v[0], 2.0 * vn, rtol=1e-6)
    np.testing.assert_allclose(v[2], vn, rtol=1e-3)  # elastic: e = 1 to the leapfrog's O((omega dt)^2)


@pytest.mark.parametrize("mu", [1e6, 1e30])
def test_very_large_friction_sticks_without_nan(mu):
    """mu -> infinity at R = 1 um: a sticking contact with k_s = 2/7 k_n oscillates tangentially with the
    normal frequency, so the contact-point slip reverses: v_x' = 3/7 v_t, omega' = 10/7 v_t / R
    (impulse theory with J = 2/5 m R^2).  Tolerance 1%: the incremental shear spring is first order in
    dt (measured 2% at omega dt = 0.04, 0.45% at omega dt = 0.01, the step used here)."""
    radius = 1e-6
    params = dem.LinearContact.create(normal_stiffness=1e2, shear_stiffness=2.0 / 7.0 * 1e2, friction=mu)
    final, vn = _wall_impact(params, radius, 2.0, fraction=0.005)
    vt = 2.0 * vn
    v = np.asarray(final.velocity, float)[0]
    w = np.asarray(final.angular_velocity, float)[0]
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(w)) and bool(jnp.all(jnp.isfinite(final.wall_shear)))
    np.testing.assert_allclose(v[0], 3.0 / 7.0 * vt, rtol=1e-2)
    np.testing.assert_allclose(w[1], 10.0 / 7.0 * vt / radius, rtol=1e-2)
    np.testing.assert_allclose(v[2], vn, rtol=1e-2)


def test_radii_from_one_micrometre_to_one_metre_in_float32():
    """Hertz glass spheres (G = 20 GPa, nu = 0.25) at 1 m/s: overlap/R is scale-free, so a scene of radius R
    near the origin keeps its contact resolution in float32 from 1 um to 1 m: peak overlap and contact
    time match Hertz theory within 1% (as in verification.hertz_impact), and the three scales agree."""
    g_mod, nu, v = 2.0e10, 0.25, 1.0
    params = dem.HertzMindlin.create(shear_modulus=g_mod, poisson_ratio=nu)
    e_star = g_mod / (1.0 - nu)
    relative = []
    for radius in (1e-6, 1e-3, 1.0):
        mass = DENSITY * 4.0 / 3.0 * math.pi * radius**3
        overlap_ref, _, time_ref = _hertz_reference(e_star, radius / 2, mass / 2, 2 * v)
        dt = time_ref / 300
        state = dem.init([[0.0, 0.0, 0.0], [2 * radius + 4 * v * dt, 0.0, 0.0]], radius, params, dt=dt, density=DENSITY,
                         velocity=[[v, 0.0, 0.0], [-v, 0.0, 0.0]])
        assert dt < float(dem.critical_time_step(state, params))
        final, (x, _) = _trajectory(state, params, 350)
        x = np.asarray(x, float)[:, :, 0]
        overlap = np.maximum(2 * radius - (x[:, 1] - x[:, 0]), 0.0)
        assert overlap[-1] == 0.0
        np.testing.assert_allclose(overlap.max(), overlap_ref, rtol=1e-2)
        np.testing.assert_allclose(np.sum(overlap > 0) * dt, time_ref, rtol=1e-2)
        np.testing.assert_allclose(float(final.velocity[1, 0] - final.velocity[0, 0]), 2 * v, rtol=1e-3)  # elastic
        relative.append(overlap.max() / radius)
    np.testing.assert_allclose(relative, relative[0], rtol=1e-3)


def test_coordinates_far_from_the_origin_against_the_radius_are_refused_in_float32():
    """A 1 um sphere at 1 m from the origin: float32 spaces coordinates 1.2e-7 m apart, 12% of the radius."""
    params = dem.HertzMindlin.create(shear_modulus=2e10, poisson_ratio=0.25)
    position = [[1.0, 1.0, 1.0], [1.0 + 2.1e-6, 1.0, 1.0]]
    with pytest.raises(ParameterError, match=r"\|x\|_max / R_min = 1e\+06.*allowed up to position_resolution = 0\.0001.*float64"):
        dem.init(position, 1e-6, params, dt=1e-12)
    # the remedies named in the message: a local origin, or float64
    local = np.asarray(position) - np.asarray(position)[0]
    dem.init(local, 1e-6, params, dt=1e-12)
    with precision("float64"):
        state = dem.init(position, 1e-6, params, dt=1e-12)
        assert state.position.dtype == jnp.float64
    # a wall far away along its normal counts too
    walls = dem.make_walls([[0.0, 0.0, -1.0]], [[0.0, 0.0, 1.0]])
    with pytest.raises(ParameterError, match="position_resolution"):
        dem.init(local, 1e-6, params, dt=1e-12, walls=walls)


def test_large_initial_overlap_is_refused_by_default_and_pushes_apart_elastically_when_allowed():
    params = dem.LinearContact.create(normal_stiffness=1e6)
    with pytest.raises(ParameterError, match=r"overlap by 0\.0005 \(50\.0% of the smaller radius\); allowed up to max_initial_overlap = 10\.0%"):
        _pair(params, 1e-7, 0.0, gap=-0.5 * RADIUS)
    with pytest.raises(ParameterError, match="coincident centres"):
        dem.init([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], RADIUS, params, dt=1e-7, density=DENSITY, max_initial_overlap=10.0)
    # Allowed: the stored energy k u0^2 / 2 is released elastically, v_rel = u0 omega (0.1%: leapfrog energy error).
    omega = math.sqrt(1e6 / (0.5 * MASS))
    for fraction in (0.5, 0.9):
        dt = 0.02 * _pair_critical_dt(params)
        state = _pair(params, dt, 0.0, gap=-fraction * RADIUS, max_initial_overlap=1.0)
        final, _ = _trajectory(state, params, PAIR_STEPS)
        v = np.asarray(final.velocity, float)[:, 0]
        np.testing.assert_allclose(v[1] - v[0], fraction * RADIUS * omega, rtol=1e-3)


def test_hertz_dt_above_half_the_rayleigh_step_is_refused_and_creates_energy_when_forced():
    """Hertz contacts had no cap below the Rayleigh step: two undamped soft spheres (G = 1 MPa, R = 1 cm, 2 m/s
    head-on) were accepted at 0.95 of it and rebounded with e = 2.45.  Above HERTZ_DT_FRACTION = 0.5 dem.init
    refuses; at 0.5 the rebound is elastic to about 1 %."""
    from particlejax.dem.init import HERTZ_DT_FRACTION
    from particlejax.dem.timestep import rayleigh_time_step

    radius, density, speed = 0.01, 2500.0, 2.0
    hertz = dem.HertzMindlin.create(shear_modulus=1e6, poisson_ratio=0.3, gravity=(0.0, 0.0, 0.0))
    rayleigh = float(rayleigh_time_step(radius, density, 1e6, 0.3))

    def collide(fraction, **kw):
        gap = 0.02 * radius
        state = dem.init([[-radius - gap / 2, 0.0, 0.0], [radius + gap / 2, 0.0, 0.0]], radius, hertz,
                         dt=fraction * rayleigh, density=density, velocity=[[speed / 2, 0, 0], [-speed / 2, 0, 0]],
                         friction=False, rotation=False, box=[0.2, 0.1, 0.1], origin=[-0.1, -0.05, -0.05], **kw)
        n = int(round(8 * radius / speed / state.dt)) + 50
        final = jax.jit(lambda s: jax.lax.fori_loop(0, n, lambda _, x: dem.step(x, hertz), s))(state)
        v = np.asarray(final.velocity, float)[:, 0]
        return (v[1] - v[0]) / speed

    assert HERTZ_DT_FRACTION == 0.5
    with pytest.raises(ParameterError, match=r"0\.60 of the Rayleigh time step .*creates energy.*allowed: 0 < dt <= 0\.5"):
        collide(0.6)
    assert collide(0.5) == pytest.approx(1.0, abs=0.02)
    assert collide(0.95, allow_unstable_dt=True) > 1.5  # what the refusal prevents


def test_dt_at_and_above_critical_is_refused_with_dt_and_the_critical_value():
    params = dem.LinearContact.create(normal_stiffness=1e6, normal_damping=0.3)
    crit = _pair_critical_dt(params)
    for dt in (crit, 1.01 * crit):
        with pytest.raises(ParameterError, match=rf"dt = {dt:.4g} is at or above the critical time step {crit:.4g}.*reduce dt"):
            _pair(params, dt, 1.0, gap=RADIUS)
    # Stable but garbage: between 0.5 and 1 of critical a two-step contact creates energy; refused too.
    with pytest.raises(ParameterError, match=rf"0\.80 of the critical time step {crit:.4g}.*creates energy.*allowed: 0 < dt <= 0\.5"):
        _pair(params, 0.8 * crit, 1.0, gap=RADIUS)
    # What the refusal prevents (allow_unstable_dt): undamped, at 0.9 of critical a collision that starts
    # early in a step rebounds with e ~ 1.9 (energy created) ...
    elastic = dem.LinearContact.create(normal_stiffness=1e6)
    crit0 = _pair_critical_dt(elastic)
    velocity = 0.01 * RADIUS * math.sqrt(1e6 / (0.5 * MASS))
    assert max(_restitution_unchecked(elastic, 0.9 * crit0, velocity, phase) for phase in (0.1, 0.5, 0.9)) > 1.5
    # ... while at 0.5 of critical (3 steps per contact) it is coarse but creates no energy.
    assert max(_restitution_unchecked(elastic, 0.5 * crit0, velocity, phase) for phase in (0.1, 0.5, 0.9)) < 1.01


def _restitution_unchecked(params, dt, velocity, phase):
    """Head-on restitution at any dt; the contact starts ``phase`` of a step after a step boundary."""
    state = _pair(params, dt, velocity, gap=(2.0 - phase) * velocity * dt, allow_unstable_dt=True)
    final, _ = _trajectory(state, params, PAIR_STEPS)
    v = np.asarray(final.velocity, float)[:, 0]
    return (v[1] - v[0]) / velocity


def test_walls_do_not_relax_the_pair_critical_step():
    """With walls and two moving particles the pair oscillator (m* = m/2) still sets the bound; only a
    single moving particle gets the wall bound (m* = m), sqrt(2) larger."""
    params = dem.LinearContact.create(normal_stiffness=1e6)
    walls = dem.box_walls([-3 * RADIUS] * 3, [5 * RADIUS] * 3)
    pair = dem.init([[0.0, 0.0, 0.0], [3 * RADIUS, 0.0, 0.0]], RADIUS, params, dt=1e-30, density=DENSITY, walls=walls)
    single = dem.init([[0.0, 0.0, 0.0]], RADIUS, params, dt=1e-30, density=DENSITY, walls=walls)
    # the pair scene with one particle pinned (same structure as ``pair``: no extra compilation)
    pinned = dem.init([[0.0, 0.0, 0.0], [3 * RADIUS, 0.0, 0.0]], RADIUS, params, dt=1e-30, density=DENSITY, walls=walls,
                      fixed=[True, False])
    expected_pair = 2.0 / math.sqrt(1e6 / (0.5 * MASS))
    np.testing.assert_allclose(float(dem.critical_time_step(pair, params)), expected_pair, rtol=1e-6)
    np.testing.assert_allclose(float(dem.critical_time_step(single, params)), math.sqrt(2) * expected_pair, rtol=1e-6)
    np.testing.assert_allclose(float(dem.critical_time_step(pinned, params)), math.sqrt(2) * expected_pair, rtol=1e-6)


def test_blow_up_just_above_critical_is_caught_naming_dt_and_the_critical_value():
    """dt = 1.05 critical (overridden) in a compressed periodic chain: the runner stops with dt and the estimate."""
    params = dem.LinearContact.create(normal_stiffness=1e4)
    chain = [[0.0, 1.0, 1.0], [0.96, 1.0, 1.0], [1.92, 1.0, 1.0]]
    kwargs = dict(periodic=True, box=[2.88, 3.0, 3.0], velocity=[[0.1, 0, 0], [0, 0, 0], [-0.1, 0, 0]])
    crit = float(dem.critical_time_step(dem.init(chain, 0.5, params, dt=1e-6, **kwargs), params))
    state = dem.init(chain, 0.5, params, dt=1.05 * crit, allow_unstable_dt=True, **kwargs)
    with pytest.raises(SimulationError, match=rf"NaN/Inf at step \d+.*dt = {1.05 * crit:.3g} is at or above the critical time step {crit:.3g}"):
        run(dem.step, state, params, 4000, save_every=100)


def test_single_particle_falls_as_half_g_t_squared():
    """Leapfrog is exact for constant acceleration once the half-step velocity starts at v(-dt/2) = -g dt/2:
    z(t) = z0 - g t^2 / 2 and v(t - dt/2) = -g (t - dt/2), to float32 round-off of 1000 additions
    (bound n eps / 2 = 6e-5; measured 6.5e-6, tolerance 3e-5)."""
    g, dt, n = 9.81, 1e-3, 1000
    params = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, -g))
    state = dem.init([[0.0, 0.0, 0.0]], 0.5, params, dt=dt, velocity=[[0.0, 0.0, 0.5 * g * dt]])
    final, (x, _) = _trajectory(state, params, n)
    t = dt * np.arange(1, n + 1)
    z = np.asarray(x, float)[:, 0, 2]
    np.testing.assert_allclose(z, -0.5 * g * t**2, rtol=3e-5, atol=3e-5 * 0.5 * g * t[-1] ** 2)
    np.testing.assert_allclose(float(final.velocity[0, 2]), -g * (n - 0.5) * dt, rtol=3e-5)
    np.testing.assert_allclose(float(final.time), n * dt, rtol=3e-5)


def test_no_contacts_at_all_is_ballistic():
    """A sparse gas with friction and rotation on but no contact: x = x0 + v t, spins and histories untouched."""
    params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, friction=0.5)
    position = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 4.0, 4.0]])
    rng = np.random.default_rng(1)
    velocity = rng.uniform(-1, 1, position.shape)
    spin = rng.uniform(-1, 1, position.shape)
    state = dem.init(position, 0.5, params, dt=1e-3, velocity=velocity, angular_velocity=spin, min_neighbours=0,
                     box=[12, 12, 12], origin=[-4, -4, -4])
    assert int(np.sum(np.asarray(state.neighbors.idx) < 3)) == 0  # an empty neighbour table
    final, _ = _trajectory(state, params, 200)
    # float32: 200 additions of v dt at |x| <= 4 round to n * spacing(4) / 2 = 4.8e-5 at most
    np.testing.assert_allclose(np.asarray(final.position), position + velocity * 0.2, rtol=0, atol=5e-5)
    np.testing.assert_array_equal(np.asarray(final.velocity), np.asarray(state.velocity))
    np.testing.assert_array_equal(np.asarray(final.angular_velocity), np.asarray(state.angular_velocity))
    np.testing.assert_array_equal(np.asarray(final.shear), 0.0)


def test_all_particles_fixed_follow_their_prescribed_motion():
    """Kinematic particles (overlapping, under gravity) move at their given velocity; no critical step applies."""
    params = dem.LinearContact.create(normal_stiffness=1e4, friction=0.5, gravity=(0.0, 0.0, -9.81))
    position = [[0.0, 0.0, 0.0], [0.96, 0.0, 0.0], [0.0, 0.96, 0.0]]
    velocity = [[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.0, 0.0, 0.2]]
    state = dem.init(position, 0.5, params, dt=0.05, velocity=velocity, fixed=[True, True, True])
    assert math.isinf(float(dem.critical_time_step(state, params)))
    # traceable (a select, not a Python branch on the masses): the scenes' per-point checks jit it over params
    assert math.isinf(float(jax.jit(dem.critical_time_step)(state, params)))
    moving = dataclasses.replace(state, fixed=jnp.array([False, True, True]))
    assert float(jax.jit(dem.critical_time_step)(moving, params)) == float(dem.critical_time_step(moving, params)) < 1.0
    final, _ = _trajectory(state, params, 100)
    np.testing.assert_allclose(np.asarray(final.position), np.asarray(position) + np.asarray(velocity) * 5.0, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(final.velocity), np.asarray(state.velocity))
    np.testing.assert_array_equal(np.asarray(final.angular_velocity), 0.0)


def test_damping_mode_given_to_create_is_the_one_init_and_step_use():
    """LAMMPS's gamma per unit mass given once, to ``create``: the collision has the restitution of zeta = 0.3.

    (The mode used to be dropped: ``init`` read gamma as a ratio beta.)  Tolerance as for the ratio form above."""
    k, zeta = 1e6, 0.3
    gamma = 2.0 * zeta * math.sqrt(k / (0.5 * MASS))  # c = m* gamma = 2 zeta sqrt(m* k)
    params = dem.LinearContact.create(normal_stiffness=k, normal_damping=gamma, damping="per_unit_mass")
    velocity = 0.01 * RADIUS * math.sqrt(k / (0.5 * MASS))
    e, _, final, _ = _collide(params, 0.02, velocity)
    assert final.config.damping == "per_unit_mass"
    assert abs(e / _linear_reference(k, zeta)[0] - 1) < 1.5e-2, e
    with pytest.raises(ParameterError, match=r"damping='ratio' given to dem.init, but .* created with damping='per_unit_mass'"):
        _pair(params, 1e-6, velocity, damping="ratio")
    ratio_state = _pair(dem.LinearContact.create(normal_stiffness=k, normal_damping=zeta, damping="ratio"), 1e-6, velocity)
    with pytest.raises(ParameterError, match="created with damping='per_unit_mass', but the state was built with damping='ratio'"):
        dem.step(ratio_state, params)


def test_friction_without_a_shear_spring_is_refused_at_run_time():
    """shear_stiffness defaults to 0, and then (ratio damping: c_s = 2 beta_s sqrt(m k_s) = 0) the tangential force is 0
    whatever mu: a sphere sliding at 1 m/s with mu = 0.5 kept 1 m/s, where Coulomb friction brings it to 5/7 of it."""
    floor = dem.make_walls([[0, 0, 0]], [[0, 0, 1]])
    sliding = dem.LinearContact.create(normal_stiffness=1e4, friction=0.5, gravity=(0.0, 0.0, -9.81))
    state = dem.init([[0.0, 0.0, 0.5]], 0.5, sliding, dt=1e-3, velocity=[[1.0, 0.0, 0.0]], walls=floor)
    assert state.config.friction
    with pytest.raises(ParameterError, match=r"friction = 0.5 needs shear_stiffness > 0 \(it is 0, the default\)"):
        state.check_params(sliding)  # what run calls first
    state.check_params(dataclasses.replace(sliding, shear_stiffness=jnp.asarray(3e3)))
    # the per-unit-mass form has a shear dashpot of its own (c_s = gamma_s m): a viscous tangential force
    viscous = dem.LinearContact.create(normal_stiffness=1e4, friction=0.5, shear_damping=5.0, damping="per_unit_mass",
                                       gravity=(0.0, 0.0, -9.81))
    dem.init([[0.0, 0.0, 0.5]], 0.5, viscous, dt=1e-3, walls=floor, damping="per_unit_mass").check_params(viscous)


def test_run_refuses_physics_the_state_was_built_without():
    """friction, local damping or rolling resistance set in the run's parameters but not traced by the state would be
    ignored (a sliding sphere kept its speed): the runner refuses them, naming the parameter and the remedy."""
    plain = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, -9.81))
    state = dem.init([[0.0, 0.0, 0.5]], 0.5, plain, dt=1e-3, velocity=[[1.0, 0.0, 0.0]], walls=dem.make_walls([[0, 0, 0]], [[0, 0, 1]]))
    assert not state.config.friction and not state.config.local_damping
    sliding = dem.LinearContact.create(normal_stiffness=1e4, friction=0.5, gravity=(0.0, 0.0, -9.81))
    with pytest.raises(ParameterError, match=r"friction = 0.5 in the parameters, but the state was built without friction"):
        run(dem.step, state, sliding, 10, save_every=10)
    damped = dem.LinearContact.create(normal_stiffness=1e4, local_damping=0.7, gravity=(0.0, 0.0, -9.81))
    with pytest.raises(ParameterError, match=r"local_damping = 0.7 .* dem.init\(..., local_damping=True\)"):
        run(dem.step, state, damped, 10, save_every=10)
    rolling = dem.DEMParams(plain, rolling=dem.RollingResistance.create(0.3))
    with pytest.raises(ParameterError, match="rolling resistance, but the state keeps no rolling history"):
        run(dem.step, state, rolling, 10, save_every=10)
    with pytest.raises(ParameterError, match="friction must be"):  # values the constructors refuse are refused here too
        run(dem.step, state, dataclasses.replace(plain, friction=jnp.asarray(-1.0)), 10, save_every=10)
    assert int(run(dem.step, state, plain, 10, save_every=10).state.step_count) == 10


def test_step_refuses_params_without_a_model_the_state_keeps():
    """dem.step called directly (no runner check) on a state with rolling history or bonds, given params without that
    model, and the other helpers that named a missing argument: ParameterError (plain ValueErrors before)."""
    from particlejax.core import verify
    from particlejax.dem import clumps
    from particlejax.dem.timestep import clump_critical_time_step

    plain = dem.LinearContact.create(normal_stiffness=1e4, friction=0.3, gravity=(0.0, 0.0))
    box = dict(box=[6.0, 6.0], origin=[-3.0, -3.0])
    rolling = dem.DEMParams(plain, rolling=dem.RollingResistance.create(0.3))
    state = dem.init([[0.0, 0.0], [1.0, 0.0]], 0.5, rolling, dt=1e-3, **box)
    with pytest.raises(ParameterError, match=r"no RollingResistance: pass DEMParams\(contact, rolling=...\)"):
        dem.step(state, plain)
    bonded = dem.DEMParams(plain, bond=dem.ParallelBond.create(1e3, 1e3))
    state = dem.bond_contacts(dem.init([[0.0, 0.0], [1.0, 0.0]], 0.5, bonded, dt=1e-3, rotation=True, **box), bonded, gap=0.01)
    with pytest.raises(ParameterError, match=r"no ParallelBond: pass DEMParams\(contact, bond=...\)"):
        dem.step(state, plain)
    hertz = dem.HertzMindlin.create(shear_modulus=1e7, poisson_ratio=0.3, gravity=(0.0, 0.0, 0.0))
    clump = clumps.init_clumps([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 0.05, hertz, dt=1e-6, density=2500.0,
                               box=[1.0, 1.0, 1.0], origin=[-0.5, -0.5, -0.5])
    with pytest.raises(ParameterError, match="needs the material density"):
        clump_critical_time_step(clump, hertz)
    with pytest.raises(ParameterError, match="method must be one of"):
        verify.cases_for("fortran")


def test_run_checks_the_time_step_against_its_own_parameters():
    """dem.init checks dt against the parameters it is given; a run with stiffer ones could be unstable (a sphere
    dropped on a floor at 2.2x the critical step bounced to 14 m), so run checks again, unless the state was
    built with allow_unstable_dt=True."""
    soft = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, -9.81))
    floor = dem.make_walls([[0, 0, 0]], [[0, 0, 1]])
    state = dem.init([[0.0, 0.0, 0.6]], 0.5, soft, dt=2e-3, walls=floor)
    fraction = 2e-3 / float(dem.critical_time_step(state, soft))  # 0.14 of the critical step
    stiffer = lambda f: dataclasses.replace(soft, normal_stiffness=jnp.asarray(1e4 * (f / fraction) ** 2))  # noqa: E731
    with pytest.raises(ParameterError, match=r"with the parameters of this run: dt = 0.002 is at or above the critical time step"):
        run(dem.step, state, stiffer(2.2), 10, save_every=10)  # dt = 2.2 x the critical step of these parameters
    with pytest.raises(ParameterError, match=r"with the parameters of this run: dt = 0.002 is 0.60 of the critical time step"):
        run(dem.step, state, stiffer(0.6), 10, save_every=10)  # stable, but above 0.5 of critical (a linear contact)
    run(dem.step, state, stiffer(0.45), 10, save_every=10)
    # allowed at init: not checked at run either (the extremes tests below run unstable steps on purpose)
    allowed = dem.init([[0.0, 0.0, 0.6]], 0.5, soft, dt=2e-3, walls=floor, allow_unstable_dt=True)
    assert allowed.allow_unstable_dt and not state.allow_unstable_dt
    # and what the check prevents: no NaN, but the contact creates energy and the sphere dropped from 0.6
    # bounces to ~14 m (at 0.6 of critical, to 0.80 m)
    heights = np.asarray(run(dem.step, allowed, stiffer(2.2), 1000, save_every=10).frames["position"])[:, 0, 2]
    assert heights.max() > 5.0
    # under jax.grad / vmap the parameters are traced and run cannot look at them (the calibration scenes check
    # their points on the host instead: CurveModel.check_values)
    assert int(run(dem.step, state, soft, 10, save_every=10).state.step_count) == 10


def test_malformed_scenes_are_refused_naming_the_argument():
    params = dem.LinearContact.create(normal_stiffness=1e4)
    two = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]
    with pytest.raises(ParameterError, match=r"radius must be a scalar or one value per particle, shape \(2,\); got shape \(3,\)"):
        dem.init(two, [0.5, 0.5, 0.5], params, dt=1e-3)
    with pytest.raises(ParameterError, match=r"density must be .* got shape \(3,\)"):
        dem.init(two, 0.5, params, dt=1e-3, density=[1.0, 1.0, 1.0])
    with pytest.raises(ParameterError, match="walls are 2D but particles are 3D"):
        dem.init(two, 0.5, params, dt=1e-3, walls=dem.box_walls([-1, -1], [3, 1]))
    with pytest.raises(ParameterError, match="lower and upper corners of the same length"):
        dem.box_walls([0, 0], [1, 1, 1])
    with pytest.raises(ParameterError, match="wall points must be finite"):
        dem.make_walls([[0.0, np.nan, 0.0]], [[0, 0, 1]])
    with pytest.raises(ParameterError, match="gravity must be finite"):
        dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, np.nan))
    # periodic: a pair 0.195 apart in a box of 0.39 touches through both images (forces were -50, +50, not 0)
    with pytest.raises(ParameterError, match=r"periodic box side 0.39 on axis 0 must exceed .* 0.4"):
        dem.init([[0.0, 0.5, 0.5], [0.195, 0.5, 0.5]], 0.1, params, dt=1e-4, periodic=True, box=(0.39, 1.0, 1.0))
    with pytest.raises(ParameterError, match=r"window \[r_min, r_max\] = \[0.3, 0.4\] holds a fraction"):
        radii_lognormal(10, 0.1, 0.2, r_min=0.3, r_max=0.4)  # looped for ever
    with pytest.raises(ParameterError, match="r_max must be > r_min"):
        radii_lognormal(10, 0.1, 0.2, r_min=0.3, r_max=0.1)
    assert np.all(radii_lognormal(50, 0.1, 0.2, r_min=0.08, r_max=0.12) >= 0.08)


def test_the_tangential_mode_bounds_the_critical_step():
    """k_s = k_n with rotation: the contact slip oscillates sqrt(3.5) = 1.87x faster than the overlap (inverse mass
    1/m* + R^2/I* = 3.5/m*), so it sets the critical step.  At 0.499 of the normal-mode limit (accepted before) a
    pair rolling on a floor gained 11x its speed (vx 0.079 m/s instead of 5/7 x 0.01); that dt is now refused, and at
    0.499 of the new limit the pair rolls at 5/7 of its start speed (rolling without slip, to 1 %)."""
    k, beta, radius, rho = 1e4, 0.3, 0.1, 1000.0
    params = dem.LinearContact.create(k, shear_stiffness=k, normal_damping=beta, shear_damping=beta, friction=1.0,
                                      gravity=(0.0, 0.0, -9.81))
    floor = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    position = [[0.0, 0.0, 0.99 * radius], [0.5, 0.0, 0.99 * radius]]
    kw = dict(density=rho, walls=floor, velocity=[[0.01, 0.0, 0.0], [0.01, 0.0, 0.0]])
    probe = dem.init(position, radius, params, dt=1e-6, **kw)
    m_star = 0.5 * float(probe.mass[0])

    def limit(omega, zeta):  # the default predicted dashpot velocity doubles zeta (dem.timestep)
        return 2.0 * (math.sqrt(1.0 + 4.0 * zeta**2) - 2.0 * zeta) / omega

    normal = limit(math.sqrt(k / m_star), beta)
    tangential = limit(math.sqrt(3.5 * k / m_star), beta * math.sqrt(3.5))
    crit = float(dem.critical_time_step(probe, params))
    assert abs(crit / tangential - 1) < 1e-5 and tangential < 0.5 * normal
    with pytest.raises(ParameterError, match="at or above the critical time step"):
        dem.init(position, radius, params, dt=0.499 * normal, **kw)
    state = dem.init(position, radius, params, dt=0.499 * crit, **kw)
    final = run(dem.step, state, params, 500, save_every=500).state
    np.testing.assert_allclose(np.asarray(final.velocity)[:, 0], 5.0 / 7.0 * 0.01, rtol=1e-2)
    # k_s = 2/7 k_n (3.5 k_s = k_n): the two modes coincide, and the normal one is the limit as before
    matched = dataclasses.replace(params, shear_stiffness=jnp.asarray(2.0 / 7.0 * k), shear_damping=jnp.asarray(beta / math.sqrt(3.5)))
    assert abs(float(dem.critical_time_step(probe, matched)) / normal - 1) < 1e-5


def test_run_refuses_parameters_of_the_other_contact_law():
    """A state built with LinearContact run with HertzMindlin parameters silently ran Hertz physics while
    config.contact said "linear" (and the native backend raised a raw AttributeError): refused, naming both laws
    (check_params is the runner's first call: nothing is compiled)."""
    linear = dem.LinearContact.create(normal_stiffness=1e4)
    hertz = dem.HertzMindlin.create(shear_modulus=1e6, poisson_ratio=0.3)
    two = [[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]]
    state = dem.init(two, 0.1, linear, dt=1e-5)
    with pytest.raises(ParameterError, match=r"built for the linear contact law \(LinearContact, .*the parameters are HertzMindlin"):
        run(dem.step, state, hertz, 10, save_every=10)
    with pytest.raises(ParameterError, match=r"built for the linear contact law"):
        state.check_params(dem.DEMParams(hertz))
    with pytest.raises(ParameterError, match=r"built for the Hertz-Mindlin contact law \(HertzMindlin, .*the parameters are LinearContact"):
        dem.init(two, 0.1, hertz, dt=1e-5).check_params(linear)
    # the damping mode is static too: refused before its values are range-checked in the wrong mode
    per_mass = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=5.0, damping="per_unit_mass")
    with pytest.raises(ParameterError, match=r"created with damping='per_unit_mass', but the state was built with damping='ratio'"):
        state.check_params(per_mass)
    state.check_params(linear)


def test_step_refuses_parameters_of_the_other_contact_law_when_called_directly():
    """The runner's check_params is not the only door: dem.step (jitted or not; the check comes before the
    native backend's dispatch) and clumps.clump_step called by hand with the other law's parameters ran the other physics silently (a
    Linear-built pair stepped with HertzMindlin felt Hertz forces).  The law and the damping mode are static,
    so the step refuses them at trace time."""
    from particlejax.dem import clumps

    linear = dem.LinearContact.create(normal_stiffness=1e4)
    hertz = dem.HertzMindlin.create(shear_modulus=1e6, poisson_ratio=0.3)
    two = [[0.0, 0.0, 0.0], [0.195, 0.0, 0.0]]  # overlapping: the two laws give different forces
    state = dem.init(two, 0.1, linear, dt=1e-5)
    for stepper in (dem.step, jax.jit(dem.step)):
        with pytest.raises(ParameterError, match=r"built for the linear contact law \(LinearContact, .*the parameters are HertzMindlin"):
            stepper(state, hertz)
        with pytest.raises(ParameterError, match=r"built for the linear contact law"):
            stepper(state, dem.DEMParams(hertz))
    with pytest.raises(ParameterError, match=r"built for the Hertz-Mindlin contact law"):
        dem.step(dem.init(two, 0.1, hertz, dt=1e-5), linear)
    per_mass = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=5.0, damping="per_unit_mass")
    with pytest.raises(ParameterError, match=r"created with damping='per_unit_mass', but the state was built with damping='ratio'"):
        dem.step(state, per_mass)
    assert float(dem.step(state, linear).velocity[0, 0]) < 0  # the matching law still steps (pushed apart)
    clump = clumps.init_clumps([[0.0, 0.0, 0.0]], [[-0.1, 0.0, 0.0], [0.1, 0.0, 0.0]], 0.1, linear, dt=1e-5,
                               density=2500.0, method="pebbles")
    with pytest.raises(ParameterError, match=r"built for the linear contact law"):
        clumps.clump_step(clump, hertz)


def test_contact_parameters_must_be_scalars():
    """friction=[0.1, 0.2] for a 3-particle scene ran silently (broadcast over neighbour slots), [0.1, 0.2, 0.3]
    raised a raw broadcasting error, normal_stiffness=[1e4, 2e4, 3e4] a raw TypeError in init and "abc" a raw
    ValueError: a single run takes scalars (a sweep vmaps over a stacked batch, whose leaves are then tracers)."""
    with pytest.raises(ParameterError, match=r"friction must be a scalar \(one value for every contact\); got shape \(2,\)"):
        dem.LinearContact.create(normal_stiffness=1e4, friction=[0.1, 0.2])
    with pytest.raises(ParameterError, match=r"normal_stiffness must be a scalar .* got shape \(3,\)"):
        dem.LinearContact.create(normal_stiffness=[1e4, 2e4, 3e4])
    with pytest.raises(ParameterError, match=r"normal_stiffness must be a number; got 'abc'"):
        dem.LinearContact.create(normal_stiffness="abc")
    # booleans were read as numbers: create(True) made k_n = 1, friction=True mu = 1, gravity (True, False, False)
    with pytest.raises(ParameterError, match=r"normal_stiffness must be a number; got True"):
        dem.LinearContact.create(normal_stiffness=True)
    with pytest.raises(ParameterError, match=r"friction must be a number; got True"):
        dem.LinearContact.create(normal_stiffness=1e4, friction=True)
    with pytest.raises(ParameterError, match=r"gravity must be a vector of 2 or 3 numbers"):
        dem.LinearContact.create(normal_stiffness=1e4, gravity=(True, False, False))
    with pytest.raises(ParameterError, match=r"poisson_ratio must be a scalar"):
        dem.HertzMindlin.create(shear_modulus=1e6, poisson_ratio=[0.3, 0.3])
    with pytest.raises(ParameterError, match=r"gravity must be a vector of 2 or 3 components; got shape \(\)"):
        dem.LinearContact.create(normal_stiffness=1e4, gravity=-9.81)
    # rolling resistance and bond values too (an array raised a raw broadcasting ValueError in init or the step;
    # ParallelBond.create also raised a TracerArrayConversionError under vmap over the strengths)
    with pytest.raises(ParameterError, match=r"rolling_friction must be a scalar \(one value for every contact\); got shape \(2,\)"):
        dem.RollingResistance.create([0.1, 0.2])
    with pytest.raises(ParameterError, match=r"rolling_stiffness_factor must be a number; got 'x'"):
        dem.RollingResistance.create(0.1, "x")
    with pytest.raises(ParameterError, match=r"bond tensile_strength must be a scalar .* got shape \(2,\)"):
        dem.ParallelBond.create(2e4, 8e3, tensile_strength=[1e3, 2e3])
    with pytest.raises(ParameterError, match=r"bond radius_multiplier must be a scalar .* got shape \(1,\)"):
        dem.ParallelBond.create(2e4, 8e3, radius_multiplier=[1.0])
    plain = dem.LinearContact.create(normal_stiffness=1e4)
    state = dem.init([[0.0, 0.0, 0.0], [0.25, 0.0, 0.0], [0.6, 0.0, 0.0]], 0.1, plain, dt=1e-5)
    with pytest.raises(ParameterError, match=r"rolling_friction must be a scalar"):  # what run calls first
        state.check_params(dem.DEMParams(plain, rolling=dataclasses.replace(dem.RollingResistance.create(0.1),
                                                                            rolling_friction=jnp.zeros(3))))
    with pytest.raises(ParameterError, match=r"shear_damping must be a scalar .* got shape \(3,\)"):
        state.check_params(dataclasses.replace(plain, shear_damping=jnp.zeros(3)))  # what run calls first
    # traced values pass: grad and vmap over the constructor's arguments still work
    assert float(jax.grad(lambda k: dem.LinearContact.create(normal_stiffness=k).normal_stiffness)(1e4)) == 1.0
    stacked = jax.vmap(lambda mu: dem.LinearContact.create(normal_stiffness=1e4, friction=mu).friction)(jnp.asarray([0.1, 0.2]))
    assert stacked.shape == (2,)
    assert jax.vmap(lambda s: dem.ParallelBond.create(2e4, 8e3, tensile_strength=s).tensile_strength)(jnp.ones(2)).shape == (2,)


def test_init_refuses_malformed_arguments_naming_them():
    """Each of these was accepted (NaN velocities that rollout carried, a NaN origin that bypassed the
    outside-the-domain check, a NaN or negative max_initial_overlap that disabled the overlap check, a fractional
    min_neighbours) or raised a raw numpy/TypeError."""
    params = dem.LinearContact.create(normal_stiffness=1e4, friction=0.3)
    two = [[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]]
    cases = [
        (dict(velocity=np.full((2, 3), np.nan)), r"velocity must be finite"),
        (dict(velocity=np.full((2, 3), np.inf)), r"velocity must be finite"),
        (dict(angular_velocity=np.full((2, 3), np.nan)), r"angular_velocity must be finite"),
        (dict(dt=[1e-5, 2e-5]), r"dt must be a scalar; got shape \(2,\)"),
        (dict(dt="1e-5"), r"dt must be a number; got '1e-5'"),
        (dict(capacity_multiplier=np.nan), r"capacity_multiplier must be finite and in \[1, inf\)"),
        (dict(box=[1.0, 1.0]), r"box must be a scalar or 3 values \(one per axis\); got shape \(2,\)"),
        (dict(box=[1.0, 1.0, 1.0], origin=[0.0, 0.0]), r"origin must be a scalar or 3 values .* got shape \(2,\)"),
        (dict(box=[1.0, 1.0], periodic=True), r"box must be a scalar or 3 values"),
        (dict(box=[1.0, 1.0, 1.0], origin=[np.nan, 0.0, 0.0]), r"origin must be finite"),
        (dict(max_initial_overlap=np.nan), r"max_initial_overlap must be in \[0, inf\]; got nan"),
        (dict(max_initial_overlap=-1.0), r"max_initial_overlap must be in \[0, inf\]; got -1"),
        (dict(min_neighbours=2.5), r"min_neighbours must be an integer >= 0; got 2.5"),
    ]
    for kwargs, match in cases:
        kwargs = {"dt": 1e-5, **kwargs}
        with pytest.raises(ParameterError, match=match):
            dem.init(two, 0.1, params, **kwargs)
    assert dem.init(two, 0.1, params, dt=1e-5, max_initial_overlap=math.inf, min_neighbours=np.int64(1)).n_particles == 2


def test_init_refuses_an_origin_without_a_box_in_free_space():
    """origin is box's corner; given alone in free space it was silently ignored (the neighbour grid spanned the
    particles' bounding box, not the region the user named)."""
    params = dem.LinearContact.create(normal_stiffness=1e4)
    two = [[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]]
    with pytest.raises(ParameterError, match=r"origin is the corner of box .* no box was given, so it would be ignored"):
        dem.init(two, 0.1, params, dt=1e-5, origin=[-1.0, -1.0, -1.0])
    state = dem.init(two, 0.1, params, dt=1e-5, origin=[-1.0, -1.0, -1.0], box=[2.0, 2.0, 2.0])
    assert state.n_particles == 2


def test_box_walls_refuse_an_inverted_box():
    """upper < lower made walls facing outwards, and init then blamed the particles ("overlaps wall")."""
    with pytest.raises(ParameterError, match=r"box_walls needs upper > lower on every axis; got lower \[1.0, 0.0, 0.0\], upper \[0.0, 1.0, 1.0\]"):
        dem.box_walls([1, 0, 0], [0, 1, 1])
    with pytest.raises(ParameterError, match=r"box_walls needs finite corners"):
        dem.box_walls([0, 0, np.nan], [1, 1, 1])
