"""SPH at the extremes (issue 8): low resolution, Mach number at and beyond the weakly compressible limit,
a particle driven into a wall.  Each either works to a stated accuracy or fails with an error naming the cause."""

import math
import warnings

import jax
import numpy as np
import pytest

from particlejax.core import ParameterError, replace
from particlejax.core.runner import run
from particlejax.core.validation import SimulationError
from particlejax.sph import Scene, step
from particlejax.sph.model import WALL_ENTRY_FRACTION


# --------------------------------------------------------------------------- low resolution
def test_fewer_than_four_particles_across_is_refused():
    sc = Scene(0.1, 2)
    sc.add_fluid_block([0, 0], [0.3, 1.0]).add_tank([0, 0], [1, 1.5])
    with pytest.raises(ParameterError, match=r"dx must be in \(0, 0\.075\].*only 3 particles across.*at least 4"):
        sc.build(sound_speed=50.0, gravity=[0, -9.81], dt=1e-4)


# --------------------------------------------------------------------------- Mach number
def _column(sound_speed, **kw):
    sc = Scene(0.1, 2, h_factor=1.3)
    sc.add_fluid_block([0, 0], [0.5, 1.0]).add_tank([0, 0], [1.5, 1.5])
    h = 0.13
    return sc.build(sound_speed=sound_speed, reference_density=1000.0, alpha=0.05, gravity=[0.0, -9.81], dt=0.25 * h / sound_speed, **kw)


def test_mach_at_the_limit_is_accepted_silently():
    v = math.sqrt(2 * 9.81 * 1.0)  # the default expected speed: free fall from the column top
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _column(10.0 * v)


def test_mach_above_the_limit_warns_with_the_required_sound_speed():
    v = math.sqrt(2 * 9.81 * 1.0)
    with pytest.warns(UserWarning, match=rf"sound_speed=8\.859.*Mach 0\.5.*use sound_speed >= {10 * v:.4g}"):
        _column(2.0 * v)


def test_supersonic_is_refused():
    with pytest.raises(ParameterError, match=r"sound_speed must be in \[44\.29, inf\).*Mach 1\.5"):
        _column(math.sqrt(2 * 9.81) / 1.5)


def test_parameters_baked_in_at_build_must_keep_their_values():
    """The masses (rho0 dx^dim) and the hydrostatic start (c0, g) are computed by Scene.build: a run with other
    values of those was half applied (c0 50 -> 100 gave 36.8 kPa against rho g H = 9.8 kPa), so it is refused."""
    state, params = _column(50.0)
    assert state.build_values.keys() == {"reference_density", "sound_speed", "gravity", "expected_speed"}
    for name, value, shown in (("sound_speed", np.float32(100.0), "50"), ("reference_density", np.float32(1100.0), "1000"),
                               ("gravity", np.array([0.0, -5.0], np.float32), r"\[ *0\. +-9\.81\]")):
        with pytest.raises(ParameterError, match=rf"{name} must be {shown} for this state, the value Scene\.build "
                                                 rf"computed .* from; got {name}=.*Build the scene again"):
            run(step, state, replace(params, **{name: value}), 2, save_every=1)
    state.check_params(replace(params, sound_speed=np.float32(50.0), alpha=np.float32(0.2)))  # unchanged / not baked
    # the values are leaves, not static fields: a scene rebuilt with another c0 reuses the compiled step
    assert jax.tree_util.tree_structure(state) == jax.tree_util.tree_structure(_column(60.0)[0])
    # without gravity's hydrostatic start c0 is not baked in, but rho0 is (masses, walls) ...
    sc = Scene(0.1, 2, h_factor=1.3).add_fluid_block([0, 0], [0.5, 1.0]).add_tank([0, 0], [1.5, 1.5])
    state, params = sc.build(sound_speed=20.0, reference_density=1000.0, alpha=0.05, dt=1e-3, expected_max_velocity=1.0)
    assert state.build_values.keys() == {"reference_density", "expected_speed"}
    state.check_params(replace(params, sound_speed=np.float32(40.0)))
    # ... and a lowered one gets Scene.build's Mach check
    with pytest.warns(UserWarning, match=r"sound_speed=5 is below 10x the expected maximum velocity 1.*Mach 0\.2"):
        state.check_params(replace(params, sound_speed=np.float32(5.0)))
    with pytest.raises(ParameterError, match=r"sound_speed must be in \[10, inf\).*Mach 1\.25 >= 1"):
        state.check_params(replace(params, sound_speed=np.float32(0.8)))
    # given masses, summation density and no walls: rho0 enters the EOS only and may change
    sc = Scene(0.1, 2, h_factor=1.3).add_fluid_block([0, 0], [0.5, 0.5])
    state, params = sc.build(sound_speed=20.0, reference_density=1000.0, density="summation", particle_mass=10.0,
                             dt=1e-3, expected_max_velocity=1.0)
    assert state.build_values.keys() == {"expected_speed"}
    state.check_params(replace(params, reference_density=np.float32(900.0)))


# --------------------------------------------------------------------------- a particle entering a wall
@pytest.fixture(scope="module")
def block_at_wall():
    """A 6x6 block 2 dx from the left wall of a closed box, no gravity, c0 = 10, moving left at 1 (Mach 0.1)."""
    sc = Scene(0.05, 2, h_factor=1.3)
    sc.add_fluid_block([0.1, 0.1], [0.4, 0.4], velocity=[-1.0, 0.0]).add_tank([0, 0], [1, 1], open_top=False)
    return sc.build(sound_speed=10.0, reference_density=1000.0, alpha=0.1, dt=0.25 * 0.065 / 10.0, expected_max_velocity=1.0)


def test_wall_stops_an_impact_at_mach_0_1(block_at_wall):
    """Prevented by the wall model: the Adami pressure keeps every fluid particle > 0.5 dx from the wall particles."""
    state, params = block_at_wall
    res = run(step, state, params, 400, save_every=100)
    assert float(np.min(res.frames["position"][..., 0])) > 0.0
    assert float(np.min(res.state.closest_wall)) > 0.5 * state.config.dx


def test_impact_beyond_the_sound_speed_is_caught_naming_the_particle(block_at_wall):
    """Caught by the runner's health check: a block thrown at 3 c0 (bypassing Scene's Mach check) enters the wall."""
    state, params = block_at_wall
    nf = state.config.n_fluid
    state = replace(state, velocity=state.velocity.at[:nf, 0].set(-30.0))
    with pytest.raises(SimulationError, match=rf"fluid_inside_wall check failed at step \d+ \(fluid particle \d+ at .*closer than {WALL_ENTRY_FRACTION} dx.*raise sound_speed"):
        run(step, state, params, 400, save_every=100)


def test_closest_wall_keeps_the_closest_approach_after_the_fluid_leaves():
    """closest_wall is the running minimum over the steps (a particle that touched a wall within a chunk and left
    again is still caught); kept as the current distance, it forgot the approach once the fluid moved away."""
    sc = Scene(0.05, 2, h_factor=1.3)  # block_at_wall's box and block size, the block one dx from the left wall
    sc.add_fluid_block([0.0, 0.1], [0.3, 0.4], velocity=[1.0, 0.0]).add_tank([0, 0], [1, 1], open_top=False)
    state, params = sc.build(sound_speed=10.0, reference_density=1000.0, alpha=0.1, dt=0.25 * 0.065 / 10.0,
                             expected_max_velocity=1.0)
    dx = state.config.dx
    start = np.asarray(state.closest_wall)
    touching = np.isfinite(start)
    assert touching.sum() >= 6 and np.allclose(start.min(), dx)  # the first column, dx from the first wall layer
    res = run(step, state, params, 400, save_every=100)  # moving right at 1 m/s: 0.65 m in the 400 steps
    assert np.all(np.asarray(res.state.closest_wall) <= start)
    # ... while the same particles are now far from every wall particle (their current distance is not that minimum)
    nf, x = state.config.n_fluid, np.asarray(res.state.position)
    now = np.min(np.linalg.norm(x[:nf][touching, None] - x[None, nf:], axis=-1), 1)
    assert np.all(now > 2 * dx), now / dx


def test_a_density_at_or_below_zero_fails_the_health_check_naming_the_particle(block_at_wall):
    """A negative density is finite (its Tait pressure a finite tension), so the NaN check missed it: delta = 2 drove
    densities negative and the run went on. It is a pass/fail health entry now."""
    state, params = block_at_wall
    assert np.all(np.isfinite(np.asarray(state.health()["positive_density"])))
    bad = replace(state, density=state.density.at[5].set(-3.0))
    assert not np.isfinite(np.asarray(bad.health()["positive_density"])[5])
    zero = replace(state, density=state.density.at[5].set(0.0))  # "at or below": exactly 0 too (1/rho in the forces)
    assert not np.isfinite(np.asarray(zero.health()["positive_density"])[5])
    assert bad.locate_nonfinite("positive_density").startswith("(fluid particle 5 at ")
    assert "has density -3" in bad.locate_nonfinite("positive_density")
    with pytest.raises(SimulationError, match=r"initial state fails the positive_density check \(fluid particle 5 at"):
        run(step, bad, params, 2, save_every=1)


# --------------------------------------------------------------------------- input validation (audit)
def test_term_built_off_refuses_a_nonzero_parameter(block_at_wall):
    """Built without laminar viscosity / gravity: a later nonzero value would be silently ignored."""
    state, params = block_at_wall
    with pytest.raises(ParameterError, match=r"viscosity must be 0 for this state.*laminar_viscosity.*nonzero viscosity"):
        run(step, state, replace(params, viscosity=np.float32(0.1)), 2, save_every=1)
    with pytest.raises(ParameterError, match=r"gravity must be 0.*use_gravity=True"):
        run(step, state, replace(params, gravity=np.array([0.0, -9.81], np.float32)), 2, save_every=1)
    state.check_params(replace(params, alpha=np.float32(0.3)))  # a term built on may change


def test_param_dtype_must_match_the_state(block_at_wall):
    import jax.numpy as jnp

    from particlejax.core import precision

    state, params = block_at_wall
    with precision("float64"):
        with pytest.raises(ParameterError, match=r"params\.alpha must have the state's dtype float32; got float64"):
            run(step, state, replace(params, alpha=jnp.asarray(0.1, jnp.float64)), 2, save_every=1)
        # a float32 state and params stepped inside the float64 scope keep float32 (no scan carry TypeError)
        import jax

        out = jax.eval_shape(step, state, params)
    assert out.kernel_sum.dtype == state.kernel_sum.dtype == np.float32


def test_wrongly_shaped_points_and_velocities_are_refused():
    sc = Scene(0.1, 2)
    with pytest.raises(ParameterError, match=r"points must have shape \(N, 2\) in a 2D scene; got \(64, 3\)"):
        sc.add_fluid_points(np.random.default_rng(0).random((64, 3)))
    with pytest.raises(ParameterError, match=r"velocity\(points\) must have shape \(2,\) or \(100, 2\).*got \(2, 100\)"):
        sc.add_fluid_block([0, 0], [1, 1], velocity=lambda x: np.stack([np.ones(len(x)), np.zeros(len(x))]))
    with pytest.raises(ParameterError, match=r"velocity must have shape \(2,\).*got \(3,\)"):
        sc.add_fluid_block([0, 0], [1, 1], velocity=(1, 2, 3))
    with pytest.raises(ParameterError, match=r"lower must have shape \(2,\) in a 2D scene; got \(3,\)"):
        sc.add_fluid_block([0, 0, 0], [1, 1, 1])
    with pytest.raises(ParameterError, match=r"points must have shape \(N, 2\)"):
        sc.add_wall_points(np.zeros((4, 3)))
    assert not sc._fluid and not sc._walls
    sc.add_fluid_block([0, 0], [0.4, 0.4], velocity=lambda x: np.ones_like(x))
    assert sc._fluid[0].shape == sc._fluid_v[0].shape == (16, 2)


def _box_scene():
    sc = Scene(0.1, 2)
    sc.add_fluid_block([0, 0], [0.5, 0.5]).add_tank([0, 0], [1.0, 1.0])
    return sc


@pytest.mark.parametrize("kw, match", [
    (dict(gamma=0.0), r"gamma must be in \(0, inf\); got 0"),
    (dict(gamma=-7.0), r"gamma must be in \(0, inf\); got -7"),
    (dict(initial_density=0.0), r"initial_density must be in \(0, inf\); got 0"),
    (dict(initial_density=lambda x: -np.ones(len(x))), r"initial_density must be in \(0, inf\)"),
    # total_energy divided by gamma - 1: NaN (Tait) or inf (polytropic)
    (dict(gamma=1.0), r"gamma must not be 1 with eos='tait' .* eos='linear' is Tait's gamma = 1 limit"),
    (dict(gamma=1.0, eos="polytropic"), r"gamma must not be 1 with eos='polytropic'"),
    # the kernel-sum density replaced it without a word
    (dict(initial_density=1234.0, density="summation"), r"initial_density is used with density='continuity' only"),
    # the XSPH velocity and the TVF acceleration shared one array: xsph_epsilon = 0 moved particles 2000x further
    (dict(xsph=True, transport_pressure=1000.0), r"xsph and transport_velocity cannot be combined"),
    # ignored by p = K rho^gamma, with a zero gradient
    (dict(eos="polytropic", background_pressure=500.0), r"background_pressure must be 0 with eos='polytropic'"),
    (dict(delta=2.0), r"delta must be in \[0, 1\]; got 2"),  # diverged to |v| ~ 1e5 without a NaN
])
def test_bad_gamma_and_initial_density_are_refused(kw, match):
    with pytest.raises(ParameterError, match=match):
        _box_scene().build(sound_speed=50.0, dt=1e-4, **kw)


def test_empty_and_coincident_fluid_are_refused():
    with pytest.raises(ParameterError, match=r"the fluid block holds no lattice point"):  # inverted: refused at once
        Scene(0.1, 2).add_fluid_block([1, 1], [0, 0])
    with pytest.raises(ParameterError, match=r"no fluid particles \(n_fluid must be >= 1\)"):
        Scene(0.1, 2).add_tank([0, 0], [2, 2]).build(sound_speed=50.0, dt=1e-4)
    sc = _box_scene().add_fluid_block([0, 0], [0.5, 0.5])  # the same block twice
    with pytest.raises(ParameterError, match=r"fluid particles must be at least 0\.01 dx=0\.001 apart: 50 fluid particles"):
        sc.build(sound_speed=50.0, dt=1e-4)


# --------------------------------------------------------------------------- parameter ranges (audit)
@pytest.mark.parametrize("kw, match", [
    (dict(viscosity=-1.0), r"viscosity must be in \[0, inf\); got -1"),
    (dict(dt=-1.0), r"dt must be in \(0, inf\); got -1"),
    (dict(sound_speed=0.0), r"sound_speed must be in \(0, inf\); got 0"),
    (dict(alpha=-0.1), r"alpha must be in \[0, inf\); got -0\.1"),
    (dict(background_pressure=np.nan), r"background_pressure must be finite.*got nan"),
    (dict(gravity=(0.0, np.nan)), r"gravity must be finite.*got \[0, nan\]"),
    (dict(gravity=(0.0, 0.0, -9.81)), r"gravity must be a vector of length 2; got shape \(3,\)"),
])
def test_make_params_refuses_out_of_range_values(kw, match):
    from particlejax.sph import make_params

    with pytest.raises(ParameterError, match=match):
        make_params(2, **kw)


def test_make_params_passes_traced_values_through():
    import jax

    from particlejax.sph import make_params

    assert float(jax.grad(lambda nu: 2.0 * make_params(2, viscosity=nu).viscosity)(0.5)) == 2.0


def test_fluid_beyond_a_periodic_domain_is_refused_and_an_odd_length_warns():
    """A block longer than the periodic domain wrapped onto itself (78 particles where the box holds 60) and was
    NaN after one step; a length of 10.5 dx left a gap at the seam (kernel-sum density 851 against 1010)."""
    def scene(block_x, domain_x):
        sc = Scene(0.1, 2, periodic=[True, False], domain=([0.0, 0.0], [domain_x, 1.0]))
        return sc.add_fluid_block([0, 0], [block_x, 0.6]).add_tank([0, 0], [domain_x, 1.0])

    with pytest.raises(ParameterError, match=r"fluid particle 60 at \[1.05, 0.05\] lies outside the periodic domain on axis 0"):
        scene(1.3, 1.0).build(sound_speed=50.0, gravity=[0.0, -9.81], dt=1e-4)
    with pytest.warns(UserWarning, match=r"the periodic length 1.05 on axis 0 is 10.5 dx, not a whole number"):
        scene(1.05, 1.05).build(sound_speed=50.0, gravity=[0.0, -9.81], dt=1e-4)
    assert scene(1.0, 1.0).build(sound_speed=50.0, gravity=[0.0, -9.81], dt=1e-4)[0].config.n_fluid == 60


def test_building_under_grad_is_refused_with_the_way_to_differentiate():
    """np.asarray of the traced value raised TracerArrayConversionError."""
    import jax

    with pytest.raises(ParameterError, match=r"Scene.build needs concrete parameter values; got traced \['sound_speed'\]"):
        jax.grad(lambda c0: _box_scene().build(sound_speed=c0, dt=1e-4)[0].density.sum())(50.0)


def test_run_refuses_a_background_pressure_the_polytropic_state_ignores():
    state, params = _box_scene().build(sound_speed=50.0, dt=1e-4, eos="polytropic", gamma=2.0)
    with pytest.raises(ParameterError, match=r"background_pressure must be 0 with eos='polytropic'"):
        state.check_params(replace(params, background_pressure=np.asarray(500.0, np.float32)))


@pytest.mark.parametrize("name, value, match", [
    ("viscosity", -0.1, r"viscosity must be in \[0, inf\); got -0\.1"),
    ("dt", -1e-4, r"dt must be in \(0, inf\); got -0\.0001"),
    ("sound_speed", -10.0, r"sound_speed must be in \(0, inf\); got -10"),
    ("alpha", -0.1, r"alpha must be in \[0, inf\); got -0\.1"),
    ("reference_density", np.array([1000.0, 1.0]), r"reference_density must be a scalar; got shape \(2,\)"),
])
def test_run_refuses_out_of_range_params(block_at_wall, name, value, match):
    """State.check_params (the runner's hook, concrete params) applies Scene.build's ranges: a negative viscosity ran
    and pumped energy in.  The config is switched to laminar viscosity so that the range, not the built-off check,
    is what refuses it (check_params compiles nothing)."""
    import dataclasses

    state, params = block_at_wall
    state = replace(state, config=dataclasses.replace(state.config, laminar_viscosity=True))
    bad = replace(params, **{name: np.asarray(value, np.float32)})
    with pytest.raises(ParameterError, match=match):
        state.check_params(bad)
    if name == "viscosity":
        with pytest.raises(ParameterError, match=match):
            run(step, state, bad, 2, save_every=1)


# --------------------------------------------------------------------------- geometry and build inputs (audit)
def test_inverted_tank_and_empty_obstacles_are_refused():
    sc = Scene(0.1, 2)
    with pytest.raises(ParameterError, match=r"upper must be > lower in every axis.*lower=\[1, 1\], upper=\[0, 0\]"):
        sc.add_tank([1, 1], [0, 0])
    with pytest.raises(ParameterError, match=r"upper must be > lower in every axis.*lower=\[0, 1\], upper=\[1, 0\]"):
        sc.add_tank([0, 1], [1, 0])
    with pytest.raises(ParameterError, match=r"vertices must have shape \(N, 2\) with N >= 3.*got \(2, 2\)"):
        sc.add_obstacle_polygon([[0, 0], [1, 1]])
    with pytest.raises(ParameterError, match=r"the box obstacle holds no lattice point"):
        sc.add_obstacle_box([1, 1], [0, 0])
    assert not sc._walls


def test_non_finite_points_and_velocities_are_refused():
    sc = Scene(0.1, 2)
    with pytest.raises(ParameterError, match=r"points must be finite; got \[nan, 0\.3\] \(row 1"):
        sc.add_fluid_points([[0.0, 0.0], [np.nan, 0.3]])
    with pytest.raises(ParameterError, match=r"velocity must be finite"):
        sc.add_fluid_block([0, 0], [0.6, 0.6], velocity=(np.nan, 0.0))
    with pytest.raises(ParameterError, match=r"lower must be finite"):
        sc.add_fluid_block([0, np.nan], [0.6, 0.6])
    assert not sc._fluid


@pytest.mark.parametrize("kw, match", [
    (dict(gravity=(0.0, np.nan)), r"gravity must be finite"),
    (dict(background_pressure=np.nan), r"background_pressure must be finite"),
    (dict(cfl=np.nan), r"cfl must be finite and in \(0, 1\]; got nan"),
    (dict(skin_factor=np.nan), r"skin_factor must be finite and in \[0, inf\); got nan"),
    (dict(skin_factor=-1.0), r"skin_factor must be in \[0, inf\); got -1"),
    (dict(expected_max_velocity=np.nan), r"expected_max_velocity must be finite"),
    (dict(particle_mass=np.ones(5)), r"particle_mass must be a scalar or have shape \(25,\).*got \(5,\)"),
    (dict(reference_density=[1000.0, 1.0]), r"reference_density must be a scalar; got shape \(2,\)"),
])
def test_non_finite_and_misshapen_build_inputs_are_refused(kw, match):
    with pytest.raises(ParameterError, match=match):
        _box_scene().build(sound_speed=50.0, dt=1e-4, **kw)


def test_scene_arguments_and_lattice_spacing():
    from particlejax.sph import lattice

    with pytest.raises(ParameterError, match=r"dim must be an integer in \[1, 3\]; got 2\.0"):
        Scene(0.1, dim=2.0)
    assert Scene(0.1, 2, periodic=True, domain=([0, 0], [1, 1])).periodic == (True, True)  # a bool means every axis
    with pytest.raises(ParameterError, match=r"domain must be \(lower, upper\) with upper > lower \(finite\) on the periodic axes; got lower=\[1, 0\]"):
        Scene(0.1, 2, periodic=(True, False), domain=([1, 0], [0, 1]))
    for dx in (0.0, -0.1):
        with pytest.raises(ParameterError, match=r"dx must be in \(0, inf\)"):
            lattice([0, 0], [1, 1], dx)
