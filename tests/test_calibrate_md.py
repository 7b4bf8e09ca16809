"""LJ epsilon, sigma from ensemble averages: the fluctuation Jacobian, its gradient check, and recovery.

One small system for every test (N = 108, all pairs, r_cut = 2.5 sigma fixed physically, argon units),
so the sampler compiles once.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax.calibrate import md as cmd, verification
from particlejax.core import ParameterError, precision

EPS, SIG = cmd.ARGON["epsilon"], cmd.ARGON["sigma"]
TEMPERATURE = 0.85 * EPS
SYSTEM = cmd.LJSystem(108, r_cut=2.5 * SIG, mass=EPS / SIG**2)
POINTS = [cmd.StatePoint(TEMPERATURE, rho / SIG**3) for rho in (0.8, 0.86)]


@pytest.fixture(scope="module")
def configurations():
    smp = cmd.Sampler(SYSTEM, POINTS[1], seed=3)
    return smp.edge, smp.sample({"epsilon": EPS, "sigma": SIG}, 500, 12, 20)


def test_fluctuation_jacobian_is_the_derivative_of_the_reweighted_average(configurations):
    """float64: the fluctuation formula = jax.jacrev of the reweighted average = central differences of it."""
    edge, samples = configurations
    with precision("float64"):
        R = jnp.asarray(np.asarray(samples), jnp.float64)
        z0 = jnp.log(jnp.asarray([EPS, SIG]))
        mean, jac, _ = cmd.fluctuation_average(R, edge, z0, SYSTEM, TEMPERATURE)
        target = np.asarray(mean) * np.array([1.01, 0.9])  # a loss away from its minimum
        scale = np.array([1.0, 0.1])

        def loss(z):
            return jnp.sum(((cmd.reweighted_average(R, edge, z, z0, SYSTEM, TEMPERATURE) - target) / scale) ** 2)

        vg = jax.jit(jax.value_and_grad(loss))
        value, grad = vg(z0)
        # the chain rule through the fluctuation Jacobian gives the same gradient
        r = (np.asarray(mean) - target) / scale
        assert np.asarray(grad) == pytest.approx(2 * (r / scale) @ np.asarray(jac), rel=1e-9)
        # fourth-order central differences: the reweighting exponent changes by beta dU/dlog(theta) ~ 1e3 per
        # unit z (U is extensive), so the second-order stencil's h^2 error is ~1e-5 relative at h = 1e-5
        h = 1e-5
        for i in range(2):
            e = jnp.eye(2, dtype=jnp.float64)[i] * h
            f = lambda k: float(vg(z0 + k * e)[0])  # noqa: E731
            fd = (-f(2) + 8 * f(1) - 8 * f(-1) + f(-2)) / (12 * h)
            assert float(grad[i]) == pytest.approx(fd, rel=1e-6)
        # the epsilon column in closed form, independent of the reweighted estimator above (a sign or beta error made
        # in both passed it): every energy scales as epsilon (shifted U, truncated u + tail, the virial part of p; the
        # kinetic rho T does not), so d<A>/dlog eps = <A - A_kin> - cov(A, U) / T, from per-sample observables
        U, u, p = (np.asarray(a) for a in jax.jit(jax.vmap(lambda x: jnp.stack(cmd.observables(x, edge, z0, SYSTEM, TEMPERATURE))))(R).T)
        cov = lambda a: np.mean((a - a.mean()) * (U - U.mean()))  # noqa: E731  (the formula's <A U> - <A><U>)
        kinetic = SYSTEM.n_particles * TEMPERATURE / edge**3
        assert float(jac[0, 0]) == pytest.approx(u.mean() - cov(u) / TEMPERATURE, rel=1e-9)  # float64 rounding only
        assert float(jac[1, 0]) == pytest.approx(p.mean() - kinetic - cov(p) / TEMPERATURE, rel=1e-9)
        # the block-average standard error of the Jacobian (12 samples, 3 blocks): finite and positive
        err = cmd.fluctuation_jacobian_error(R, edge, z0, SYSTEM, TEMPERATURE, blocks=3)
        assert err.shape == (2, 2) and np.all(np.isfinite(err)) and np.all(err > 0)
        # sanity of the physics: raising epsilon lowers the energy (~ -|u| per unit log eps), raising sigma at
        # fixed density raises the liquid's pressure steeply (repulsion)
        assert float(jac[0, 0]) < 0.5 * float(mean[0]) and float(jac[1, 1]) > 0


def test_recovery_from_50_percent_off():
    """The "lj_recovery" verification case at small size: target from MD at the truth (its own seed), start
    epsilon x0.5, sigma x1.5, both within 1% (N = 108, r_c = 2.5 sigma, rho* 0.8 and 0.86: this file's SYSTEM)."""
    system, points, _ = verification.lj_setup("small")
    assert system == SYSTEM and points == POINTS  # one compiled sampler for the whole file
    res = verification.lj_recovery("small")
    err = {k: abs(res.values[k] / v - 1) for k, v in (("epsilon", EPS), ("sigma", SIG))}
    assert max(err.values()) < verification.TOLERANCE, (res.values, err)
    # the z-scored residuals at the end are statistical: chi^2 of 4 residuals well below a misfit's
    assert float(res.residual @ res.residual) < 50
    # it stopped early (tol = 0.005): two consecutive Gauss-Newton steps below tol, before the 20 allowed
    # (history: one row per iteration, then the one precise final step)
    small = np.abs(np.asarray(res.history["step"][:-1])).max(axis=1) < 0.005
    assert len(small) < 20 and small[-2:].all() and not (small[:-2] & small[1:-1]).any(), small


def test_bad_inputs_raise():
    with pytest.raises(ParameterError, match="box edge"):
        cmd.LJSystem(32, r_cut=2.5 * SIG).box(cmd.StatePoint(TEMPERATURE, 0.8 / SIG**3))
    with pytest.raises(ParameterError, match="n_particles"):
        cmd.Sampler(cmd.LJSystem(100, r_cut=2.0 * SIG), cmd.StatePoint(TEMPERATURE, 0.5 / SIG**3))
    with pytest.raises(ParameterError, match="temperature"):
        cmd.StatePoint(-1.0, 0.01)
    with pytest.raises(ParameterError, match=r"melt_steps must be an integer >= 0; got -5"):
        cmd.LJSystem(melt_steps=-5)
    with pytest.raises(ParameterError, match=r"melt_temperature must be in \(0, inf\)"):
        cmd.LJSystem(melt_temperature=0.0)
    with pytest.raises(ParameterError, match=r"n_particles must be an integer >= 4; got 108.0"):
        cmd.LJSystem(108.0)
    with pytest.raises(ParameterError, match="use"):
        cmd.gauss_newton_ensemble(SYSTEM, POINTS, np.zeros((2, 2)), {"epsilon": EPS, "sigma": SIG}, use="virial")
