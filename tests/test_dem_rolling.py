"""Rolling resistance (rrlinear): off by default, validated, differentiable (the physics is checked in cases_advanced)."""

import dataclasses
import math

import jax
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError
from particlejax.core.precision import precision
from particlejax.core.runner import rollout


def test_rolling_is_off_by_default_and_traces_nothing():
    params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, friction=0.5)
    state = dem.init([[0, 0, 0], [1.0, 0, 0]], 0.5, params, dt=1e-4)
    assert state.rolling is None and state.wall_rolling is None and not state.config.rolling
    assert jax.eval_shape(dem.step, state, params).rolling is None  # traced, not run op by op


def test_rolling_history_is_allocated_and_needs_rotation():
    contact = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, gravity=(0.0, 0.0))
    params = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.1))
    walls = dem.make_walls([[0.0, 0.0]], [[0.0, 1.0]])
    state = dem.init([[0, 0.5], [1.0, 0.5]], 0.5, params, dt=1e-4, walls=walls)
    assert state.rolling.shape == (1, 2, state.neighbors.idx.shape[1]) and state.wall_rolling.shape == (1, 2, 1)
    with pytest.raises(ParameterError, match="rolling resistance needs rotation=True"):
        dem.init([[0, 0.5], [1.0, 0.5]], 0.5, params, dt=1e-4, rotation=False)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: dem.RollingResistance.create(-0.1), r"rolling_friction must be in \[0"),
        (lambda: dem.RollingResistance.create(0.1, 0.0), r"rolling_stiffness_factor must be in \(0"),
    ],
)
def test_bad_rolling_parameters_are_refused(make, match):
    with pytest.raises(ParameterError, match=match):
        make()


def test_rolling_resistance_without_a_shear_stiffness_is_refused():
    """k_r = f_r k_s R~^2: with LinearContact's default shear_stiffness = 0 the rolling moment stayed 0 whatever
    rolling_friction was (a spinning sphere on a floor kept its spin), and nothing said so."""
    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, -9.81))
    params = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.1))
    walls = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    state = dem.init([[0.0, 0.0, 0.5]], 0.5, params, dt=1e-4, walls=walls, allow_unstable_dt=True)
    with pytest.raises(ParameterError, match=r"rolling_friction = 0.1 needs shear_stiffness > 0"):
        state.check_params(params)
    frictionless = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.0))  # no resistance asked for
    state.check_params(frictionless)


def test_rolling_gradients_match_finite_differences():
    with precision("float64"):
        radius, density, k_n, g = 0.01, 2500.0, 1.0e5, 9.81
        mass = density * 4.0 / 3.0 * math.pi * radius**3
        contact = dem.LinearContact.create(normal_stiffness=k_n, shear_stiffness=2.0 / 7.0 * k_n, normal_damping=0.5,
                                           gravity=(0.0, 0.0, -g))
        # A soft rolling spring: the moment first loads elastically, then reaches its cap, so
        # the final spin depends on both the stiffness factor and mu_r.
        params = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.1, 1e-3))
        walls = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
        state = dem.init([[0.0, 0.0, radius - mass * g / k_n]], radius, params, dt=5e-5, density=density, walls=walls,
                         angular_velocity=[[0.0, 5.0, 0.0]])

        def objective(p):
            return rollout(dem.step, state, p, 400, save_every=20).state.angular_velocity[0, 1]

        # one compiled program gives the gradient and the values for the finite differences
        value_and_grad = jax.jit(jax.value_and_grad(objective))
        grad = value_and_grad(params)[1].rolling
        for name in ("rolling_friction", "rolling_stiffness_factor"):
            value = getattr(params.rolling, name)
            h = 1e-6 * float(value)
            shifted = lambda d: dataclasses.replace(params, rolling=dataclasses.replace(params.rolling, **{name: value + d}))  # noqa: E731
            fd = (float(value_and_grad(shifted(h))[0]) - float(value_and_grad(shifted(-h))[0])) / (2 * h)
            assert fd != 0.0, f"{name}: no dependence, the test would prove nothing"
            np.testing.assert_allclose(float(getattr(grad, name)), fd, rtol=1e-5, err_msg=name)


def test_critical_time_step_bounds_the_rolling_spring_mode():
    """The rolling spring k_r = f_r k_s R^2 (on a wall) spins a sphere at omega_r^2 = f_r k_s R^2 / I: with f_r = 20
    it is faster than the contact modes, and a resting sphere at 0.45 of the old limit gained spin (omega_r dt = 3.4)
    with no error.  The step now takes 2 / omega_r, and a sphere at 0.45 of it spins down."""
    import math

    from particlejax.core.runner import run

    with precision("float64"):
        r, rho, k, g, f_r = 0.01, 2500.0, 1e5, 9.81, 20.0
        m = rho * 4 / 3 * math.pi * r**3
        contact = dem.LinearContact.create(normal_stiffness=k, shear_stiffness=k, friction=0.5, normal_damping=0.3,
                                           gravity=(0.0, 0.0, -g))
        params = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.5, f_r))
        floor = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])

        def sphere(dt):
            return dem.init([[0.0, 0.0, r - m * g / k]], r, params, dt=dt, density=rho, walls=floor,
                            angular_velocity=[[0.0, 0.1, 0.0]])

        limit = 2.0 / math.sqrt(f_r * k * r**2 / (0.4 * m * r**2))
        assert float(dem.critical_time_step(sphere(1e-6), params)) == pytest.approx(limit, rel=1e-9)
        assert float(dem.critical_time_step(sphere(1e-6), contact)) > 3 * limit  # the contact modes alone
        with pytest.raises(ParameterError, match="dt"):
            sphere(1.5 * limit)
        final = run(dem.step, sphere(0.45 * limit), params, 2000, save_every=500, keep_frames=False).state
        assert float(np.linalg.norm(np.asarray(final.angular_velocity))) < 1e-3


def test_hertz_critical_time_step_bounds_a_stiff_rolling_spring():
    """With Hertz-Mindlin the rolling mode was left out: at f_r = 300, 0.45 of the (unchanged) Rayleigh step was
    accepted and a resting sphere's spin flipped every step and never stopped (|omega| 0.1 -> 0.09 in 4000 steps).
    The step is now the Rayleigh step over sqrt(f_r R^2 m / (3.5 I)), below 2 / omega_r of Mindlin's k_s at the
    static overlap; PFC's f_r = 1 keeps the Rayleigh-based step; clumps likewise."""
    import math

    from particlejax.core.runner import run
    from particlejax.dem import clumps

    with precision("float64"):
        r, rho, shear_modulus, nu, g = 0.01, 2500.0, 1e7, 0.3, 9.81
        m = rho * 4 / 3 * math.pi * r**3
        floor = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
        sag = (m * g / (4 / 3 * shear_modulus / (1 - nu) * math.sqrt(r))) ** (2 / 3)
        mindlin = 4 * shear_modulus * math.sqrt(r * sag) / (2 - nu)  # k_s at the static overlap
        contact = dem.HertzMindlin.create(shear_modulus=shear_modulus, poisson_ratio=nu, normal_damping=0.3,
                                          friction=0.5, gravity=(0.0, 0.0, -g))

        def sphere(params, dt):
            return dem.init([[0.0, 0.0, r - sag]], r, params, dt=dt, density=rho, walls=floor,
                            angular_velocity=[[0.0, 0.1, 0.0]])

        gentle = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.5, 1.0))
        stiff = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.5, 300.0))
        plain = float(dem.critical_time_step(sphere(gentle, 1e-7), contact))
        assert float(dem.critical_time_step(sphere(gentle, 1e-7), gentle)) == plain
        crit = float(dem.critical_time_step(sphere(stiff, 1e-7), stiff))
        rayleigh = float(dem.timestep.rayleigh_time_step(r, rho, shear_modulus, nu))
        assert crit == pytest.approx(rayleigh / math.sqrt(300.0 * 2.5 / 3.5), rel=1e-9)
        assert crit < 2.0 / math.sqrt(300.0 * mindlin / (0.4 * m))
        final = run(dem.step, sphere(stiff, 0.45 * crit), stiff, 4000, save_every=1000, keep_frames=False).state
        assert float(np.linalg.norm(np.asarray(final.angular_velocity))) < 1e-3
        dimer = clumps.init_clumps([[0.0, 0.0, 0.05]], [[-r, 0, 0], [r, 0, 0]], r, stiff, dt=1e-7, density=rho,
                                   walls=floor)
        loose = clumps.init_clumps([[0.0, 0.0, 0.05]], [[-r, 0, 0], [r, 0, 0]], r, gentle, dt=1e-7, density=rho,
                                   walls=floor)
        assert dem.timestep.clump_critical_time_step(dimer, stiff, rho) < 0.3 * dem.timestep.clump_critical_time_step(
            loose, gentle, rho)


def test_rolling_resistance_does_not_resist_twisting():
    """rrlinear resists the bend rotation only (its tangent-plane part): a sphere resting on a floor and
    spinning about the floor normal feels no rolling moment and keeps its spin, while its neighbour
    rolling in place about a tangent axis (the control: the resistance is on) spins down."""
    with precision("float64"):
        radius, density, k_n, g = 0.01, 2500.0, 1.0e5, 9.81
        mass = density * 4.0 / 3.0 * math.pi * radius**3
        contact = dem.LinearContact.create(normal_stiffness=k_n, shear_stiffness=2.0 / 7.0 * k_n, normal_damping=0.5,
                                           gravity=(0.0, 0.0, -g))
        params = dem.DEMParams(contact, rolling=dem.RollingResistance.create(0.1))
        walls = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
        z = radius - mass * g / k_n  # resting overlap
        state = dem.init([[0.0, 0.0, z], [0.1, 0.0, z]], radius, params, dt=5e-5, density=density, walls=walls,
                         angular_velocity=[[0.0, 0.0, 5.0], [0.0, 5.0, 0.0]])
        final = jax.jit(lambda s: jax.lax.fori_loop(0, 400, lambda _, x: dem.step(x, params), s))(state)
        omega = np.asarray(final.angular_velocity)
        # no torque acts on the twisting sphere: its spin is unchanged up to float64 roundoff (a twisting
        # moment capped at mu_r R m g would take 5 mu_r g / (2R) * 0.02 s = 4.9 rad/s off)
        np.testing.assert_allclose(omega[0], [0.0, 0.0, 5.0], rtol=0, atol=1e-12)
        assert omega[1, 1] < 4.0, f"the rolling sphere must spin down (omega_y = {omega[1, 1]})"
