"""DEM input checks and time-step limits: the predictor's damped leapfrog limit, the damped Hertz step, generators, servo.

The default step (``predict_velocity=True``) feeds the dashpots v(t - dt/2) + a(t - dt) dt/2; the leapfrog limit
2 (sqrt(1 + zeta^2) - zeta) / omega holds only for the half-step velocity v(t - dt/2), the predictor's is
2 (sqrt(1 + 4 zeta^2) - 2 zeta) / omega (det(M + I) = 4 - 8 zeta h - h^2 of the (x, v, a) amplification matrix).
"""

import math

import jax
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError
from particlejax.dem import generate
from particlejax.dem.servo import add_servo
from particlejax.dem.timestep import clump_critical_time_step, rayleigh_time_step

R, RHO, K = 0.01, 1000.0, 1e4
MASS = RHO * 4.0 / 3.0 * math.pi * R**3
FLOOR = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])


def _spectral_radius(h, zeta, predict):
    """|largest eigenvalue| of one step of x'' = -x - 2 zeta v* (omega = 1, h = omega dt) as dem.step does it:
    a_n = -x_n - 2 zeta v*, v* = v_{n-1/2} (+ a_{n-1} h / 2 with the predictor), v_{n+1/2} = v_{n-1/2} + a_n h,
    x_{n+1} = x_n + v_{n+1/2} h, on the state (x_n, v_{n-1/2}, a_{n-1})."""
    a = np.array([-1.0, -2.0 * zeta, -zeta * h if predict else 0.0])
    v = np.array([0.0, 1.0, 0.0]) + h * a
    x = np.array([1.0, 0.0, 0.0]) + h * v
    return max(abs(np.linalg.eigvals(np.stack([x, v, a]))))


def _numerical_limit(zeta, predict):
    """The largest stable h on a fine grid, refined by bisection (the first h where the spectral radius exceeds 1)."""
    grid = np.linspace(1e-3, 2.5, 2500)
    first = next(h for h in grid if _spectral_radius(h, zeta, predict) > 1.0 + 1e-12)
    lo, hi = first - grid[1] + grid[0], first
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _spectral_radius(mid, zeta, predict) <= 1.0 + 1e-12 else (lo, mid)
    return lo


@pytest.mark.parametrize("damping, normal, shear, friction", [
    ("ratio", 0.3, 0.0, 0.0),
    ("ratio", 1.0, 0.0, 0.0),
    ("per_unit_mass", 600.0, 0.0, 0.0),  # zeta = gamma / (2 omega) = 0.19
    ("ratio", 0.1, 0.4, 0.5),  # friction + rotation: the shear mode, omega_t = sqrt(3.5 k / m), zeta_t = 0.4 sqrt(3.5)
])
def test_critical_time_step_is_the_exact_limit_with_and_without_the_predictor(damping, normal, shear, friction):
    """critical_time_step returned the half-step velocity's limit 2 (sqrt(1 + zeta^2) - zeta) / omega for the default
    predictor too, whose exact limit is the same with zeta -> 2 zeta (zeta = 0.5: 0.83 / omega, not 1.24); the
    half-step variant (predict_velocity=False) keeps its limit."""
    contact = dem.LinearContact.create(normal_stiffness=K, shear_stiffness=K, normal_damping=normal, shear_damping=shear,
                                       friction=friction, damping=damping)
    for predict in (True, False):
        state = dem.init([[0.0, 0.0, 2 * R]], R, contact, dt=1e-7, density=RHO, walls=FLOOR, predict_velocity=predict)
        mass = float(state.mass[0])
        factor = 3.5 if friction else 1.0  # the slip's inverse mass 1/m + R^2/I = 3.5/m (spheres)
        omega = math.sqrt(factor * K / mass)
        zeta = (shear if friction else normal) * math.sqrt(factor) if damping == "ratio" else normal / (2.0 * omega)
        z = 2.0 * zeta if predict else zeta
        closed = 2.0 * (math.sqrt(1.0 + z * z) - z) / omega
        crit = float(dem.critical_time_step(state, contact))
        assert crit == pytest.approx(closed, rel=1e-5), predict
        assert crit * omega == pytest.approx(_numerical_limit(zeta, predict), rel=1e-5), predict


def _resting(contact, dt, predict):
    """A sphere on a floor, lifted by 0.1 of its static sag; allow_unstable_dt so that both states share one program."""
    sag = MASS * 9.81 / K
    return dem.init([[0.0, 0.0, R - 0.9 * sag]], R, contact, dt=dt, density=RHO, walls=FLOOR, predict_velocity=predict,
                    allow_unstable_dt=True), R - sag, 0.1 * sag


@jax.jit
def _heights(state, contact):
    def body(s, _):
        s = dem.step(s, contact)
        return s, s.position[0, 2]

    return jax.lax.scan(body, state, None, length=300)[1]


def test_resting_sphere_is_stable_below_the_limit_and_grows_above_it():
    """beta_n = 0.5: a sphere resting on a floor at 0.95 of critical_time_step settles, at 1.05 (allowed) its
    offset grows, with the predictor (the default) and without.  With the predictor the old estimate 1.236 / omega
    was 1.49 times the true limit 0.828 / omega: at 0.95 of it the spectral radius per step is 1.97."""
    contact = dem.LinearContact.create(normal_stiffness=K, normal_damping=0.5, gravity=(0.0, 0.0, -9.81))
    for predict in (True, False):
        crit = float(dem.critical_time_step(_resting(contact, 1e-7, predict)[0], contact))
        for fraction, stable in ((0.95, True), (1.05, False)):
            state, z_eq, amplitude = _resting(contact, fraction * crit, predict)
            offset = np.abs(np.asarray(_heights(state, contact)) - z_eq)
            # measured: 0.95 -> max 0.38, last 50 steps 0.002 of the initial offset; 1.05 -> 31 (predictor), 137
            if stable:
                assert (np.all(np.isfinite(offset)) and offset.max() <= 1.5 * amplitude
                        and offset[-50:].max() < 0.1 * amplitude), (predict, fraction)
            else:
                assert not np.all(np.isfinite(offset)) or offset.max() > 10 * amplitude, (predict, fraction)


def test_damped_hertz_step_is_reduced_by_the_damping():
    """Hertz: the Rayleigh step took no damping.  Two soft spheres (G = 1 MPa, R = 1 cm) meeting at 2 m/s with
    beta_n = 0.7 and the predictor rebounded with e = 0.95 at 0.4 of it (accepted) where the converged e is 0.02:
    now the limit is Rayleigh x (sqrt(1 + 1.4^2) - 1.4) = 0.32 Rayleigh, 0.4 is refused naming it, and at the
    largest accepted dt (0.5 of the limit) e matches the converged value."""
    g_mod, nu, rho, v = 1e6, 0.3, 2500.0, 2.0
    hertz = dem.HertzMindlin.create(g_mod, nu, normal_damping=0.7, gravity=(0.0, 0.0, 0.0))
    rayleigh = float(rayleigh_time_step(R, rho, g_mod, nu))

    def pair(dt, **kw):
        gap = 1e-4 + 0.5 * v * dt
        return dem.init([[-R - gap, 0.0, 0.0], [R + gap, 0.0, 0.0]], R, hertz, dt=dt, density=rho,
                        velocity=[[v / 2, 0.0, 0.0], [-v / 2, 0.0, 0.0]], box=[0.2, 0.1, 0.1], origin=[-0.1, -0.05, -0.05], **kw)

    crit = float(dem.critical_time_step(pair(1e-7), hertz))
    assert crit / rayleigh == pytest.approx(math.sqrt(1 + 1.4**2) - 1.4, rel=1e-5)
    with pytest.raises(ParameterError, match=rf"at or above the critical time step {crit:.4g}.*allowed: 0 < dt < {crit:.4g}"):
        pair(0.4 * rayleigh)
    # half-step velocities (predict_velocity=False): zeta = beta_n, limit 0.52 Rayleigh, so 0.4 is above its 0.5 cap
    lagged = float(dem.critical_time_step(pair(1e-7, predict_velocity=False), hertz))
    assert lagged / rayleigh == pytest.approx(math.sqrt(1 + 0.7**2) - 0.7, rel=1e-5)
    with pytest.raises(ParameterError, match=rf"0\.77 of the Rayleigh time step {lagged:.4g} \(reduced by the damping"):
        pair(0.4 * rayleigh, predict_velocity=False)

    def restitution(dt):
        state = pair(dt, allow_unstable_dt=True)  # one program for both dt
        final = jax.jit(lambda s: jax.lax.fori_loop(0, int(0.01 / dt), lambda i, s: dem.step(s, hertz), s))(state)
        return float(final.velocity[1, 0] - final.velocity[0, 0]) / v

    pair(0.5 * crit)  # accepted
    converged = restitution(0.02 * rayleigh)
    assert 0.01 < converged < 0.04
    assert abs(restitution(0.5 * crit) - converged) < 0.005


def test_hertz_clump_step_is_reduced_by_the_damping_without_the_predictor():
    """clump_step's dashpots see the half-step velocities: a one-pebble Hertz clump gets the Rayleigh step times
    sqrt(1 + beta^2) - beta, the step of the same sphere built with predict_velocity=False (it took no damping)."""
    from particlejax.dem import clumps

    hertz = dem.HertzMindlin.create(1e7, 0.3, normal_damping=0.5, gravity=(0.0, 0.0, 0.0))
    state = clumps.init_clumps([[0.0, 0.0, 2 * R]], [[0.0, 0.0, 0.0]], R, hertz, dt=1e-7, density=2500.0, walls=FLOOR,
                               method="pebbles", box=[1.0, 1.0, 1.0], origin=[-0.5, -0.5, -0.1])
    sphere = dem.init([[0.0, 0.0, 2 * R]], R, hertz, dt=1e-7, density=2500.0, walls=FLOOR, predict_velocity=False)
    expect = float(rayleigh_time_step(R, 2500.0, 1e7, 0.3)) * (math.sqrt(1.25) - 0.5)
    assert clump_critical_time_step(state, hertz, 2500.0) == pytest.approx(expect, rel=1e-5)
    assert float(dem.critical_time_step(sphere, hertz)) == pytest.approx(expect, rel=1e-5)


@pytest.mark.parametrize("passing", [[0.2, 0.6, 1.0], [0.0, 0.5, 0.9]])
def test_sieve_curve_must_cover_the_sample(passing):
    """passing[0] > 0 or passing[-1] < 1 was renormalised silently: [0.2, 0.6, 1] by number gave 0 passing the first
    sieve and 0.5 the second, not the 0.2 and 0.6 asked for."""
    with pytest.raises(ParameterError, match=rf"passing must start at 0 .*got passing\[0\] = {passing[0]:g} and passing\[-1\] = {passing[-1]:g}"):
        generate.radii_from_sieve(100, [1.0, 2.0, 4.0], passing, by="number")
    r = generate.radii_from_sieve(100, [1.0, 2.0, 4.0], [1e-13, 0.5, 1.0 - 1e-13], by="number")  # round-off is fine
    assert r.shape == (100,)


@pytest.mark.parametrize("max_tries", [1.5, 0, True])
def test_random_packing_refuses_a_bad_max_tries(max_tries):
    """max_tries = 1.5 raised a raw TypeError from range(); 0 placed nothing and blamed the box."""
    with pytest.raises(ParameterError, match=rf"max_tries must be an integer >= 1; got {max_tries!r}"):
        generate.random_packing(np.full(3, 0.1), [0.0, 0.0], [1.0, 1.0], max_tries=max_tries)


def test_add_servo_refuses_an_empty_wall_list():
    """walls=[] built a servo that controls no wall (every wall kept its prescribed velocity)."""
    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0))
    state = dem.init(np.array([[0.3, 0.3], [0.7, 0.7]]), 0.1, contact, dt=1e-4, walls=dem.box_walls([0, 0], [1, 1]))
    with pytest.raises(ParameterError, match=r"walls must name at least one of the box walls \[0, 1, 2, 3\]"):
        add_servo(state, contact, 10.0, walls=[])
    assert np.asarray(add_servo(state, contact, 10.0, walls=[0]).servo.active).tolist() == [True, False, False, False]


def test_hertz_mindlin_stiffnesses_are_the_textbook_ones():
    # the head-on Hertz case never sees k_t and the oblique/incline cases are linear: a doubled Mindlin stiffness
    # passed every physics test (only the native-vs-XLA comparison caught it).  Textbook forms (Johnson 1985, two
    # spheres of one material): 1/E* = 2 (1 - nu^2) / E, E = 2 G (1 + nu); 1/G* = 2 (2 - nu) / G; a = sqrt(R* d);
    # F = 4/3 E* sqrt(R*) d^1.5, k_n = dF/dd = 2 E* a, k_t = 8 G* a (Mindlin)
    from particlejax.dem.contact import stiffness

    g, nu, reduced_radius = 3.0e9, 0.27, 2.5e-3
    params = dem.HertzMindlin.create(shear_modulus=g, poisson_ratio=nu)
    young = 2.0 * g * (1.0 + nu)
    e_star = 1.0 / (2.0 * (1.0 - nu**2) / young)
    g_star = 1.0 / (2.0 * (2.0 - nu) / g)
    overlap = np.array([1e-7, 1e-6, 1e-5])
    force, k_n, k_t = (np.asarray(v, float) for v in stiffness(params, jax.numpy.asarray(overlap),
                                                                 jax.numpy.asarray(reduced_radius)))
    a = np.sqrt(reduced_radius * overlap)
    np.testing.assert_allclose(force, 4.0 / 3.0 * e_star * np.sqrt(reduced_radius) * overlap**1.5, rtol=1e-6)
    np.testing.assert_allclose(k_n, 2.0 * e_star * a, rtol=1e-6)
    np.testing.assert_allclose(k_t, 8.0 * g_star * a, rtol=1e-6)
    np.testing.assert_allclose(k_t / k_n, 2.0 * (1.0 - nu) / (2.0 - nu), rtol=1e-6)  # Mindlin's ratio


def test_fixed_must_be_a_mask():
    """fixed=[0.2, 0] was cast to [True, False] without a word; 0/1 and bools are masks."""
    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0))
    pos = np.array([[0.3, 0.3], [0.7, 0.7]])
    with pytest.raises(ParameterError, match=r"fixed must be a boolean mask .*got values \[0\.  0\.2\]"):
        dem.init(pos, 0.1, contact, dt=1e-4, fixed=[0.2, 0])
    for mask in ([1, 0], [True, False], [1.0, 0.0]):
        assert np.asarray(dem.init(pos, 0.1, contact, dt=1e-4, fixed=mask).fixed).tolist() == [True, False]


def test_unbalanced_force_ratio_counts_gravity():
    """Two discs resting on the floor at the static overlap m g / k: the ratio read 1.0 (contact forces only), so a
    sample prepared under gravity never converged; PFC's unbalanced force includes the body forces."""
    from particlejax.core import precision
    from particlejax.dem.preparation import unbalanced_force_ratio

    with precision("float64"):
        k, r, g = 1e4, 0.5, 9.81
        contact = dem.LinearContact.create(normal_stiffness=k, gravity=(0.0, -g))
        mass = math.pi * r**2  # density 1, per unit thickness
        d = mass * g / k
        state = dem.init([[2.0, r - d], [4.0, r - d]], r, contact, dt=1e-4, density=1.0,
                         walls=dem.box_walls((0, 0), (6, 6)), max_initial_overlap=1.0)
        assert unbalanced_force_ratio(state, contact) < 1e-10


def test_compact_retargets_an_existing_servo_and_names_max_steps():
    """compact(s1, p, 20) on the state a compact(.., 10) returned held 10 and reported success; max_steps = 0 (what
    install_stress passed when the expansion used the whole budget) raised an UnboundLocalError."""
    from particlejax.dem.preparation import compact

    contact = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=5e3, friction=0.5, normal_damping=0.3,
                                       gravity=(0.0, 0.0))
    radii = np.random.default_rng(0).uniform(0.4, 0.6, 30)
    pos = generate.random_packing(radii, (0, 0), (8.0, 8.0), seed=1)
    state = dem.init(pos, radii, contact, dt=2e-3, density=1.0, walls=dem.box_walls((0, 0), (8.0, 8.0)), rotation=True,
                     friction=True, local_damping=True)
    with pytest.raises(ParameterError, match=r"max_steps must be an integer >= 1; got 0"):
        compact(state, contact, 10.0, max_steps=0)
    first, _ = compact(state, contact, 10.0, chunk=500, balance_tolerance=1e-2)
    second, _ = compact(first, contact, 20.0, chunk=500, balance_tolerance=1e-2)
    np.testing.assert_allclose(np.asarray(second.servo.target), 20.0)
    np.testing.assert_allclose(np.asarray(second.servo.stress), 20.0, rtol=0.011)  # compact's own tolerance, 1 %
