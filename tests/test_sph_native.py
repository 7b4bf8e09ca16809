"""The fused C++ SPH pass (backend="native") against the XLA step: same states to round-off, same gradients,
clean refusals (features it lacks, no compiler)."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax.core import ParameterError, precision, replace
from particlejax.core.runner import advance as advance_steps
from particlejax.sph import native, step
from particlejax.sph.cases import dam_break, poiseuille, toy_star

pytestmark = pytest.mark.skipif(not native.available(), reason="no C++ compiler for the native SPH kernel")


def _native(state):
    """The same scene on the native pass (one scene build instead of two; Scene.build(backend="native") is
    the user's way, exercised in test_native_equals_xla_dam_break_float32)."""
    native.load()
    return replace(state, config=dataclasses.replace(state.config, backend="native"))


def _run(state, params, n):
    return jax.jit(lambda s, p: advance_steps(step, s, p, n))(state, params)


def _close(a, b, fields=("position", "velocity", "density", "pressure", "acceleration"), rtol=1e-5):
    for f in fields:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        scale = np.abs(x).max() + 1e-30
        assert np.abs(x - y).max() <= rtol * scale, (f, np.abs(x - y).max(), scale)


def test_native_equals_xla_dam_break_float32():
    # continuity density, Tait, artificial viscosity, delta-SPH with the hydrostatic correction, free-slip walls
    sx, params = dam_break(10)
    sn, _ = dam_break(10, backend="native")
    assert sn.config.backend == "native" and sx.config.backend == "xla"
    one = jax.jit(step)  # one compilation per backend
    a, b = one(sx, params), one(sn, params)
    # One step: round-off.  The continuity density is ρ + S_new - S_old with kernel sums S ~ ρ0 = 1000 that
    # the two backends add in different orders: a few float32 ulps of ρ0 (measured 2.4e-7 of it), which the
    # Tait EOS turns into ρ0 c0² 2.4e-7 ≈ 0.9 Pa, 4.8e-5 of the largest pressure ρ g 2a (measured); the
    # accelerations and velocities follow (3.2e-5, 1.6e-5).
    _close(a, b, fields=("position", "density", "kernel_sum"), rtol=1e-6)
    _close(a, b, fields=("velocity", "pressure", "acceleration"), rtol=1e-4)
    for _ in range(39):  # 40 steps: the walls push back and the rows start to slide; round-off growth only
        a, b = one(a, params), one(b, params)
    _close(a, b, fields=("position", "density"), rtol=1e-5)  # measured 7.9e-8, 1.7e-6
    _close(a, b, fields=("velocity",), rtol=1e-3)  # measured 1.2e-4


def test_native_equals_xla_periodic_no_slip_summation_float64():
    # summation density, linear EOS, Morris viscosity with no-slip ghost velocities, a periodic axis
    with precision("float64"):
        sx, params, _ = poiseuille(10)
        sn = _native(sx)
        a, b = _run(sx, params, 30), _run(sn, params, 30)
        _close(a, b, rtol=1e-9)  # pressure = c0^2 (rho - rho0): cancellation
        assert float(jnp.max(jnp.abs(a.velocity))) > 1e-3  # it moved


def test_grad_through_native_equals_xla():
    # the backward pass is the XLA pass's VJP: gradients agree to round-off (the forward states do too)
    with precision("float64"):
        sx, params = dam_break(10)
        sn = _native(sx)

        def loss(state, alpha, c0):
            p = replace(params, alpha=alpha, sound_speed=c0)
            s = step(step(state, p), p)  # two steps: the second pass's backward gets cotangents of x, v, rho too
            return jnp.sum(s.velocity[: state.config.n_fluid, 0] ** 2) + 1e-6 * jnp.sum(s.pressure)

        gx = jax.jit(jax.grad(loss, argnums=(1, 2)))(sx, params.alpha, params.sound_speed)
        gn = jax.jit(jax.grad(loss, argnums=(1, 2)))(sn, params.alpha, params.sound_speed)
        for u, w in zip(gx, gn):
            assert abs(float(u)) > 0 and np.isclose(float(u), float(w), rtol=1e-8), (gx, gn)


def test_unsupported_features_refused_or_fall_back():
    with pytest.raises(ParameterError, match="polytropic"):
        toy_star(12, backend="native")  # refused before anything is allocated
    cfg = dam_break(10)[0].config
    for feature in (dict(eos="polytropic"), dict(xsph=True), dict(transport_velocity=True), dict(self_gravity=True)):
        assert native.unsupported(dataclasses.replace(cfg, **feature))
        assert native.resolve("auto", dataclasses.replace(cfg, **feature)) == "xla"
    assert native.resolve("auto", cfg) == "native"
    with pytest.raises(ParameterError, match="backend must be one of"):
        native.resolve("fortran", cfg)


_CFG = None


@pytest.fixture(autouse=True, scope="module")
def _config():
    global _CFG
    _CFG = dam_break(10)[0].config
    yield


def test_missing_compiler_falls_back_with_one_warning(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "COMPILER", "particlejax-no-such-compiler")
    monkeypatch.setenv("PARTICLEJAX_CACHE", str(tmp_path))
    monkeypatch.setitem(native._state, "lib", None)  # as in a fresh process
    monkeypatch.setitem(native._state, "error", None)
    monkeypatch.setitem(native._state, "warned", False)
    with pytest.raises(native.NativeBuildError, match="no C\\+\\+ compiler"):
        native.build()
    cfg = _CFG
    with pytest.raises(native.NativeBuildError):
        native.resolve("native", cfg)
    with pytest.warns(RuntimeWarning, match="XLA step"):
        assert native.resolve("auto", cfg) == "xla"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.resolve("auto", cfg) == "xla"  # warned once per process
