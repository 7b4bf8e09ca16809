"""Scene.build's start state and its refusals: the hydrostatic start follows the direction of gravity, periodic
axes and each column's own free surface; delta-SPH needs continuity density; empty fluid blocks, a bad mesh
``translate`` and float64 states outside their precision scope are refused; the polytropic EOS is not held to a
CFL limit of a sound speed it does not use."""

import math

import numpy as np
import pytest

from particlejax.core import ParameterError, precision, replace
from particlejax.sph import Scene, time_step_limits, total_energy, total_momentum
from particlejax.sph.model import wall_force

G = 9.81
RHO0 = 1000.0


def _fluid(state):
    """World positions and pressures of the fluid particles."""
    nf = state.config.n_fluid
    x = np.asarray(state.position[:nf]) + np.asarray(state.config.origin)
    return x, np.asarray(state.density[:nf]), np.asarray(state.pressure[:nf])


def _channel(gravity):
    """A periodic-x layer 0.4 deep on a floor (40 particles)."""
    sc = Scene(0.1, 2, periodic=(True, False), domain=([0, 0], [1.0, 1.0]))
    sc.add_fluid_block([0, 0], [1.0, 0.4]).add_tank([0, 0], [1.0, 1.0])
    return sc.build(sound_speed=50.0, reference_density=RHO0, gravity=gravity, dt=1e-4)


# --------------------------------------------------------------------------- hydrostatic start
def test_gravity_along_a_periodic_axis_starts_at_uniform_density():
    # a body force driving flow along the periodic axis: nothing to balance, uniform pressure
    state, _ = _channel([G, 0.0])
    _, rho, _ = _fluid(state)
    np.testing.assert_allclose(rho, RHO0, rtol=1e-6)
    assert "expected_speed" not in state.build_values  # no fall height along a periodic axis


def test_hydrostatic_start_follows_the_direction_of_gravity():
    state, _ = _channel([0.0, G])  # pointing up: the "surface" is the lowest row, the densest row the top one
    x, rho, p = _fluid(state)
    top, bottom = x[:, 1] > 0.3, x[:, 1] < 0.1
    assert rho[top].min() > rho[bottom].max()
    np.testing.assert_allclose(p, RHO0 * G * x[:, 1], rtol=1e-3)  # depth from the floor at y = 0


def test_wet_bed_beside_a_column_gets_its_own_free_surface():
    sc = Scene(0.1, 2)
    sc.add_fluid_block([0, 0], [0.4, 1.0])  # column, H = 1
    sc.add_fluid_block([0.8, 0], [1.6, 0.4])  # wet bed, h = 0.4
    state, _ = sc.build(sound_speed=50.0, reference_density=RHO0, gravity=[0, -G], dt=1e-4)
    x, _, p = _fluid(state)
    bed, column = x[:, 0] > 0.8, x[:, 0] < 0.4
    np.testing.assert_allclose(p[bed], RHO0 * G * (0.4 - x[bed, 1]), rtol=1e-3)
    np.testing.assert_allclose(p[column], RHO0 * G * (1.0 - x[column, 1]), rtol=1e-3)


# --------------------------------------------------------------------------- delta-SPH
def _box(**kw):
    sc = Scene(0.1, 2)
    sc.add_fluid_block([0, 0], [0.4, 0.4]).add_tank([0, 0], [0.4, 0.8])
    return sc.build(sound_speed=50.0, dt=1e-4, **kw)


def test_delta_sph_with_summation_density_is_refused():
    with pytest.raises(ParameterError, match=r"delta must be 0 with density='summation' \(delta_sph needs density='continuity'"):
        _box(density="summation", delta=0.1)
    with pytest.raises(ParameterError, match=r"delta_sph needs density='continuity'"):
        _box(density="summation", delta_sph=True)
    state, params = _box(density="summation")
    with pytest.raises(ParameterError, match=r"delta_sph needs density='continuity'.*got delta=0\.1"):
        state.check_params(replace(params, delta=0.1))


# --------------------------------------------------------------------------- empty fluid blocks
@pytest.mark.parametrize("lower, upper", [([1.5, 0.0], [1.0, 0.5]), ([0.0, 0.0], [0.5, 0.04])])
def test_inverted_or_too_thin_fluid_block_is_refused(lower, upper):
    sc = Scene(0.1, 2).add_fluid_block([0, 0], [0.5, 0.5])
    with pytest.raises(ParameterError, match=r"the fluid block holds no lattice point at dx=0\.1: upper must exceed lower"):
        sc.add_fluid_block(lower, upper)


# --------------------------------------------------------------------------- polytropic time step
def _toy_star(**kw):
    dx, k = 0.25, 0.25
    sc = Scene(dx, 2)
    axis = np.arange(-1 + 0.5 * dx, 1, dx)
    pts = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    pts = pts[np.linalg.norm(pts, axis=1) < 1]
    sc.add_fluid_points(pts)
    dt = 0.2 * 1.3 * dx / math.sqrt(2 * k)  # 0.2 h / c at the centre (rho ~ 1): above 0.25 h / sound_speed (10)
    return sc.build(eos="polytropic", gamma=2.0, polytropic_constant=k, confinement=1.0,
                    particle_mass=math.pi / 2 / len(pts), dt=dt, expected_max_velocity=0.0, **kw)


def test_polytropic_dt_is_not_held_to_the_unused_sound_speed():
    state, params = _toy_star(density="summation")  # was refused: dt must be in (0, 0.008125]
    assert np.isfinite(float(time_step_limits(state, params)["cfl"]))  # the step caps dt at its own limit
    # delta-SPH diffuses at h c0: c0 is used there, and so is its CFL limit
    with pytest.raises(ParameterError, match=r"dt must be in \(0, 0\.008125\] \(CFL limit"):
        _toy_star(density="continuity", delta=0.1)


# --------------------------------------------------------------------------- float64 outside the scope
def test_bookkeeping_refuses_a_float64_state_outside_its_scope():
    with precision("float64"):
        state, params = _box(gravity=[0, -G])
        total_energy(state, params)  # fine inside
    walls = np.arange(state.config.n_total) >= state.config.n_fluid
    for fn in (lambda: total_energy(state, params), lambda: total_momentum(state),
               lambda: time_step_limits(state, params), lambda: wall_force(state, params, walls)):
        with pytest.raises(ParameterError, match="precision must be 'float64'"):
            fn()


# --------------------------------------------------------------------------- mesh translate
_TETRA = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float), np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))


@pytest.mark.parametrize("translate, match", [
    ([np.nan, 0, 0], r"translate must be finite"),
    ([0, 0], r"translate must have shape \(3,\) \(a 3D shift\); got \(2,\)"),
])
def test_bad_mesh_translate_is_refused_by_name(translate, match):
    with pytest.raises(ParameterError, match=match):
        Scene(0.1, 3).add_obstacle_mesh(_TETRA, translate=translate)


def test_splash_headroom_is_left_against_gravity_whatever_its_direction():
    """The domain got half a fluid height of headroom above the last axis only: with gravity pointing up (or
    sideways) the side the fluid splashes towards had just the two cut-off margin."""
    def room(gravity):
        sc = Scene(0.1, 2)
        sc.add_fluid_block([0, 0], [1.0, 0.4])
        state, _ = sc.build(sound_speed=50.0, reference_density=RHO0, gravity=gravity, dt=1e-4)
        cfg = state.config
        lo, hi = np.asarray(cfg.origin), np.asarray(cfg.origin) + np.asarray(cfg.box)
        x = np.asarray(state.frame()["position"])
        return x.min(0) - lo, hi - x.max(0)  # free space below / above the fluid on each axis

    below, above = room([0.0, -G])  # below: the two cut-off margin only
    assert above[1] >= 0.5 * 0.3 + below[1] - 1e-9  # 0.3: the height between the extreme particle rows
    below, above = room([0.0, G])
    assert below[1] >= 0.5 * 0.3 + above[1] - 1e-9
    below, above = room([-G, 0.0])
    assert above[0] >= 0.5 * 0.9 + below[0] - 1e-9


def test_wall_force_with_the_transport_velocity_terms_balances_the_fluid_momentum():
    """wall_force zeroed the selected walls' masses, which leaves the V_a^2 half of the transport-velocity pressure
    term: 0.51 of the force.  The force on every wall equals -sum m_a a_a + M g (the fluid-fluid pairs cancel)."""
    from particlejax.core import precision
    from particlejax.sph import initialise_forces
    from particlejax.sph.model import forces, wall_extrapolation

    with precision("float64"):
        scene = Scene(0.05, 2, h_factor=1.3, kernel="wendland")
        scene.add_fluid_block([0, 0], [1, 0.5]).add_tank([0, 0], [1, 1.0])
        state, params = scene.build(density="summation", sound_speed=50.0, reference_density=1000.0, gravity=[0, -9.81],
                                    dt=1e-4, alpha=0.02, transport_pressure=1000 * 50.0**2)
        state = initialise_forces(state, params)
        cfg = state.config
        walls = np.arange(cfg.n_total) >= cfg.n_fluid
        force = np.asarray(wall_force(state, params, walls))
        ghost = wall_extrapolation(state.position, state.velocity, state.density, state.pressure, state.nbrs.idx, params,
                                   cfg)[2]
        acc = np.asarray(forces(state.position, state.velocity, state.density, state.pressure, state.mass, ghost,
                                state.nbrs.idx, params, cfg)[0])
    mass = np.asarray(state.mass)[: cfg.n_fluid]
    balance = -np.sum(mass[:, None] * acc, 0) + mass.sum() * np.array([0.0, -9.81])
    np.testing.assert_allclose(force, balance, rtol=1e-9, atol=1e-6)


def test_kernels_refuse_a_smoothing_length_that_is_not_positive():
    """Kernel.w(0.1, 0.0) gave NaN (a ZeroDivisionError for a Python float), h = -0.5 finite nonsense (-5e4 at r = 5)."""
    from particlejax.sph import get_kernel

    for name in ("wendland", "cubic_spline", "gaussian"):
        kernel = get_kernel(name, 2)
        for h in (0.0, -0.5, float("nan")):
            with pytest.raises(ParameterError, match=r"h \(the smoothing length\) must be in \(0, inf\)"):
                kernel.w(0.1, h)
            with pytest.raises(ParameterError, match=r"h \(the smoothing length\) must be in \(0, inf\)"):
                kernel.dw(0.1, h)
        assert float(kernel.w(0.1, 0.5)) > 0
        # grad_i W(r_ij) = dW/dr r_ij / r: along -r_ij (dW/dr < 0: the kernel falls away from j), zero at r = 0
        rij = np.array([[0.3, -0.4], [0.0, 0.0]])
        grad = np.asarray(kernel.grad(rij, 0.5))
        np.testing.assert_allclose(grad[0], float(kernel.dw(0.5, 0.5)) * rij[0] / 0.5, rtol=1e-6)
        assert grad[0] @ rij[0] < 0 and np.all(grad[1] == 0.0)


def test_settings_another_option_reads_are_refused_instead_of_ignored():
    """A Tait scene accepted polytropic_constant=123 and, at run time, softening=9 without self-gravity: both ran as
    the defaults (identical trajectories, zero gradients)."""
    scene = Scene(0.1, 2)
    scene.add_fluid_block([0, 0], [0.5, 0.5]).add_tank([0, 0], [1.0, 1.0])
    with pytest.raises(ParameterError, match=r"polytropic_constant is read by eos='polytropic' only"):
        scene.build(sound_speed=40.0, gravity=[0, -9.81], polytropic_constant=123.0)
    state, params = scene.build(sound_speed=40.0, gravity=[0, -9.81])
    with pytest.raises(ParameterError, match=r"softening is read by self-gravity only"):
        state.check_params(replace(params, softening=params.softening * 9))
    state.check_params(params)
