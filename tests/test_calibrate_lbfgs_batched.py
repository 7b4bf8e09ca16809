"""L-BFGS (zoom line search) with the batched DEM loss: several starts in one program, one neighbour decision per step.

The line search evaluates the loss inside a ``lax.cond`` on a per-start predicate in a ``while_loop``;
under ``jax.vmap`` that ``cond`` broadcasts the arrays the loss closes over, which ``custom_vmap``
used to reject (AssertionError) -- see :func:`particlejax.calibrate.batching.batch_aware`.
"""

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.calibrate import batching, scenes
from particlejax.calibrate.optimize import calibrate_curves


def test_batch_aware_inside_a_batched_cond_uses_the_batched_form():
    table = jnp.linspace(0.0, 1.0, 7)  # closed over: broadcast by the batched cond below
    calls = {"batched": 0}

    def single(z, a):
        return jnp.sum((z[0] * table - a) ** 2) + z[1] ** 2

    def batched(z, a):
        calls["batched"] += 1
        return jax.vmap(single, in_axes=(0, None))(z, a)

    f = batching.batch_aware(single, batched)

    def g(z):
        return jax.lax.cond(z[0] > 0.5, lambda zz: jax.value_and_grad(f)(zz, 2.0), lambda zz: (0.0 * zz[0], zz), z)

    z = jnp.asarray([[1.0, 0.3], [0.2, -0.4], [2.0, 0.1]])
    v, grad = jax.jit(jax.vmap(g))(z)
    ref_v, ref_g = jax.vmap(jax.value_and_grad(single), in_axes=(0, None))(z, 2.0)
    on = np.asarray(z[:, 0] > 0.5)
    np.testing.assert_allclose(np.asarray(v)[on], np.asarray(ref_v)[on], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(grad)[on], np.asarray(ref_g)[on], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(grad)[~on], np.asarray(z)[~on])
    assert calls["batched"] >= 1


def test_lbfgs_two_starts_batched_dem_loss_equals_plain_vmap():
    # the bouncing sphere: the smallest DEM scene with a batched loss (batch_curves, a plain vmap for a lone particle),
    # so the batch_aware path through optax's line search is what is compared here; the batched rollout's own
    # gradient is checked in test_calibrate_batching.py.  Its compile is a fraction of a multi-particle scene's
    # (measured: compression(n_side=3, load_time=0.1),
    # 2 starts, L-BFGS reaches loss 1e-8 and the truth within 2e-5 in 21 iterations, identical losses on both
    # paths, but ~150 s of compilation per path on 2 cores -- too slow for the suite)
    model = scenes.bouncing_sphere(duration=0.5, dt=1e-3, save_every=5)
    target = {k: np.asarray(v) for k, v in jax.jit(model.curves)(model.truth).items()}
    starts = {"restitution": np.asarray([0.77, 0.644]), "normal_stiffness": np.asarray([1.8e4, 2.2e4])}  # +-10%
    kw = dict(method="lbfgs", loss_tol=1e-10, max_iterations=6, progress=False)
    batched, _ = calibrate_curves(model, target, starts, **kw)  # the scene's batch_curves (default)
    plain, _ = calibrate_curves(model, target, starts, batch_loss=None, **kw)  # jax.vmap of the single-run loss
    # one sphere (no neighbour pairs): the two programs do the same arithmetic -> float32 rounding only
    np.testing.assert_allclose(batched.history["z"], plain.history["z"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batched.history["loss"], plain.history["loss"], rtol=1e-4, atol=1e-12)
    np.testing.assert_array_equal(batched.evaluations, plain.evaluations)
    loss = batched.history["loss"]
    assert np.all(loss[-1] < 0.2 * loss[0]), loss  # progress from both starts (measured ~8x in 6 iterations)


def test_lbfgs_vmapped_starts_are_independent_and_stop_early():
    # an analytic loss (compiles in ~1 s): each start of a vmapped, batch_loss run must follow its own path -- the same
    # iterates as that start alone (the DEM test above compares two vmapped paths, so state shared between starts, e.g.
    # start 0's first value and gradient carried into every start, passed it) -- and stop on loss_tol before the cap
    import math

    from particlejax.calibrate.optimize import calibrate
    from particlejax.calibrate.spaces import Parameter, ParameterSpace

    space = ParameterSpace([Parameter("a", 0.0, math.inf, "log"), Parameter("b", 0.0, math.inf, "log")])

    def loss(v):
        x, y = jnp.log(v["a"]) - 0.3, jnp.log(v["b"]) + 0.2
        return x**2 + 3.0 * y**2 + (x * y) ** 2

    starts = {"a": np.asarray([0.5, 4.0]), "b": np.asarray([2.0, 0.3])}
    kw = dict(method="lbfgs", loss_tol=1e-12, max_iterations=40, progress=False)
    both = calibrate(loss, space, starts, batch_loss=jax.vmap(loss), **kw)
    assert all(r.startswith("loss <=") for r in both.reason), both.reason
    assert both.iterations < 40 and np.all(both.converged)
    for s in range(2):
        alone = calibrate(loss, space, {k: float(v[s]) for k, v in starts.items()}, **kw)
        rows = alone.history["z"].shape[0] - 1  # its iterates before the final row
        # float32: the same arithmetic vmapped or not, up to rounding (measured ~1e-7); a shared start is O(1) off
        np.testing.assert_allclose(both.history["z"][:rows, s], alone.history["z"][:rows, 0], rtol=1e-4, atol=1e-5)
        assert alone.reason[0].startswith("loss <=") and alone.iterations < 40
