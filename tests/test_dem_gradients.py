"""jax.grad of DEM observables against central finite differences, in float64."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from particlejax import dem
from particlejax.core.precision import precision
from particlejax.core.runner import rollout


def _fd_check(objective, params, names, rel=1e-5, h_rel=1e-6):
    # One compiled program for both: the gradient, and the values for the finite differences
    # (the primal output of value_and_grad is the objective itself).  jax.grad of a jitted
    # objective plus plain calls compiled three programs (forward with residuals, backward, forward).
    value_and_grad = jax.jit(jax.value_and_grad(objective))
    _, grad = value_and_grad(params)
    for name in names:
        value = getattr(params, name)
        h = h_rel * max(abs(float(value)), 1e-3)
        plus = float(value_and_grad(dataclasses.replace(params, **{name: value + h}))[0])
        minus = float(value_and_grad(dataclasses.replace(params, **{name: value - h}))[0])
        fd = (plus - minus) / (2 * h)
        ad = float(getattr(grad, name))
        assert fd != 0.0, f"{name}: the observable does not depend on it; the test would prove nothing"
        assert abs(ad - fd) <= rel * abs(fd), f"d/d{name}: autodiff {ad:.10g} vs finite differences {fd:.10g}"


def _two_body(params, tangential):
    radius = 0.5
    return dem.init(
        [[0.0, 0.0, 0.0], [2 * radius + 1e-6, 0.0, 0.0]], radius, params, dt=2e-4, density=1.0,
        velocity=[[1.0, tangential, 0.0], [-1.0, -tangential, 0.0]], rotation=True, friction=True,
    )


def _observable(state, n_steps):
    def objective(params):
        out = rollout(dem.step, state, params, n_steps, save_every=20)
        v = out.state.velocity
        w = out.state.angular_velocity
        # mixes normal rebound, tangential rebound and spin: depends on every parameter
        return v[1, 0] + 0.7 * v[1, 1] + 0.05 * w[1, 2]
    return objective


def test_linear_two_body_gradients_match_finite_differences():
    with precision("float64"):
        # stick-then-slip oblique collision: k_n, beta_n, k_s, beta_s and mu all matter
        params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, normal_damping=0.2,
                                          shear_damping=0.1, friction=0.3)
        state = _two_body(params, tangential=0.4)
        _fd_check(_observable(state, 200), params, ["normal_stiffness", "shear_stiffness", "normal_damping", "shear_damping", "friction"])


def test_hertz_two_body_gradients_match_finite_differences():
    with precision("float64"):
        params = dem.HertzMindlin.create(shear_modulus=1e6, poisson_ratio=0.3, normal_damping=0.2,
                                         shear_damping=0.1, friction=0.3)
        state = _two_body(params, tangential=0.4)
        _fd_check(_observable(state, 200), params, ["shear_modulus", "poisson_ratio", "normal_damping", "friction"])


def test_many_contact_gradients_match_finite_differences():
    with precision("float64"):
        params = dem.LinearContact.create(normal_stiffness=2e3, shear_stiffness=600.0, normal_damping=0.3,
                                          friction=0.4, gravity=(0.0, 0.0, -9.81))
        g = np.stack(np.meshgrid(np.arange(3), np.arange(3), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
        rng = np.random.default_rng(0)
        position = 0.5 + g * 1.02 + 0.01 * rng.normal(size=g.shape)
        position[:, 2] -= 0.005
        walls = dem.box_walls([-0.1, -0.1, 0.0], [3.2, 3.2, 3.0], open_top=True)
        velocity = 0.5 * rng.normal(size=g.shape)  # sliding contacts, so that mu matters
        state = dem.init(position, 0.5, params, dt=5e-4, density=1.0, walls=walls, velocity=velocity)

        def objective(p):
            out = rollout(dem.step, state, p, 300, save_every=30)
            # mean height and mean horizontal spread: both depend on all three parameters
            z = out.state.position[:, 2]
            return jnp.mean(z) + jnp.mean(jnp.abs(out.state.velocity))

        _fd_check(objective, params, ["normal_stiffness", "normal_damping", "friction"], rel=1e-4)


def test_grad_and_vmap_over_params_do_not_recompile():
    params = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=0.1)
    state = dem.init([[0.0, 0.0, 0.0], [1.0 + 1e-6, 0.0, 0.0]], 0.5, params, dt=2e-4,
                     velocity=[[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    traces = []

    def objective(p):
        traces.append(1)
        return rollout(dem.step, state, p, 100, save_every=10).state.velocity[1, 0]

    f = jax.jit(jax.value_and_grad(objective))
    f(params)
    f(dem.LinearContact.create(normal_stiffness=2e4, normal_damping=0.3))
    assert len(traces) == 1
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x * 1.5]), params)
    rebound = jax.vmap(lambda p: rollout(dem.step, state, p, 100, save_every=10).state.velocity[1, 0])(batch)
    assert rebound.shape == (2,) and float(rebound[0]) != float(rebound[1])
